"""drafter training pieces: block labels/context alignment, online capture, position weights, and the
one-clip overfit gate (full-block acceptance closed-loop against the frozen target)."""

import json
import math

import pytest
import torch
from helpers.jobs import compose_drafter
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.data.batch import IGNORE
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.inference.capture import capture, capture_streaming
from flashdrive_train.inference.closed_loop import closed_loop, drafting_prefill, summarize
from flashdrive_train.inference.decode import decode_after_prefill
from flashdrive_train.inference.speculative import tapped
from flashdrive_train.jobs import drafter as job
from flashdrive_train.jobs.training import build_datamodule, ensure_prepared, eval_set
from flashdrive_train.model import Base
from flashdrive_train.model.drafter import Drafter, drafter_config_for, load_drafter
from flashdrive_train.schema import default_section
from flashdrive_train.schema.sections import DrafterSection


def test_blocks_context_and_labels_line_up():
    ids = torch.arange(100, 120)
    feats = torch.arange(20, dtype=torch.float32)[:, None].expand(20, 2)  # feature of token t = t
    anchor, ctx, labels = job.make_blocks(ids, feats, first=10, last=15, block=4, context_len=3)
    assert anchor.tolist() == [110, 111, 112, 113, 114]  # every CoC token, not <|cot_end|> (15)
    assert ctx[:, :, 0].tolist() == [
        [7, 8, 9],
        [8, 9, 10],
        [9, 10, 11],
        [10, 11, 12],
        [11, 12, 13],
    ]  # strictly before
    assert labels.tolist()[0] == [111, 112, 113]  # position 0 (the anchor itself) is not a label
    assert labels.tolist()[-1] == [115, IGNORE, IGNORE]  # cut at <|cot_end|>
    assert labels.tolist()[-2] == [114, 115, IGNORE]


def test_position_weights():
    w = job.position_weights(8, job.default_gamma(8))
    assert w.shape == (7,) and w[0] == 1.0 and math.isclose(float(w[1]), math.exp(-1 / 4), rel_tol=1e-6)
    assert job.default_gamma(16) == 7.0


def test_capture_equals_one_full_forward():
    model = make_model(layers=2)
    b = builder_for(model)
    ws = [clip_windows(model, 1, seed=s)[0] for s in (0, 1)]
    ids, feats, first, ends = capture(model, b, ws, [0, 1], max_new_tokens=6)
    with torch.no_grad():
        full = b(ws, with_coc=False)
        out = model.vlm(
            ids,
            full.pixel_values,
            full.image_grid_thw,
            attention_mask=ids != b.pad_id,
            output_hidden_states=True,
        )
    ref = tapped(out.hidden_states, [0, 1])
    for r, end in enumerate(ends):
        assert int(ids[r, end]) == model.token_ids["cot_end"]
        torch.testing.assert_close(feats[r, : end + 1], ref[r, : end + 1], rtol=0, atol=1e-4)


def test_streaming_capture_is_exact_with_one_layer_and_stale_with_two():
    """Contexts captured under the streaming state: with a one-layer target they equal the full
    prefill's (layer-0 KV do not depend on context); with two layers they differ (what serving sees)."""
    diffs = []
    for layers in (1, 2):
        model = make_model(layers=layers)
        b = builder_for(model)
        rollouts = [clip_windows(model, 3, seed=s) for s in (0, 1)]
        taps = list(range(layers))
        ids_f, feats_f, first, ends_f = capture(model, b, [r[-1] for r in rollouts], taps, max_new_tokens=6)
        ids_s, feats_s, first_s, ends_s = capture_streaming(model, b, rollouts, taps, max_new_tokens=6)
        assert first == first_s
        if layers == 1:
            assert torch.equal(ids_f, ids_s) and ends_f == ends_s  # the same CoC
            for r, end in enumerate(ends_f):  # every position a context can reach
                torch.testing.assert_close(
                    feats_s[r, first - 8 : end + 1], feats_f[r, first - 8 : end + 1], rtol=0, atol=1e-4
                )
        else:
            n = min(feats_f.shape[1], feats_s.shape[1])
            diffs.append(float((feats_s[:, first - 8 : n] - feats_f[:, first - 8 : n]).abs().max()))
    assert diffs[0] > 1e-3


def test_closed_loop_drafts_on_the_contexts_capture_trains_on():
    """The held-out closed loop hands the drafter the contexts the job trains it on: a one-window
    rollout the full prefill's (``capture``), a longer one the streaming state's after the earlier
    windows (``capture_streaming``); with two layers the two differ, so the choice is seen."""
    model = make_model(layers=2)
    b = builder_for(model)
    rollout = clip_windows(model, 3, seed=5)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4, context_len=8))
    taps, C = drafter.cfg.target_layer_ids, drafter.cfg.context_len
    ctxs = []
    for samples, captured in (
        ([rollout[-1]], capture(model, b, [rollout[-1]], taps, max_new_tokens=6)),
        (rollout, capture_streaming(model, b, [rollout], taps, max_new_tokens=6)),
    ):
        ids, feats, first, ends = captured
        logits, ctx, cache = drafting_prefill(model, drafter, b, samples, max_new_tokens=6)
        assert cache.length == first
        torch.testing.assert_close(ctx, feats[:, first - C : first], rtol=0, atol=1e-4)
        mask = torch.ones(1, cache.length, dtype=torch.bool)
        dec = decode_after_prefill(model, logits, cache, mask, max_new_tokens=6)
        assert dec.coc[0] == ids[0, first : ends[0]].tolist()  # the CoC the blocks are cut from
        ctxs.append(ctx)
    assert float((ctxs[0] - ctxs[1]).abs().max()) > 1e-3


def test_eval_rollouts_end_at_windows_with_streamed_predecessors(ft_setup):
    _, path, base = ft_setup
    dm = DrivingDataModule(path, Base.resolve(base).vla_config, list, batch_size=1, val_fraction=0.5)
    singles = dm.eval_rollouts(6, steps=1)
    assert [r[0].t0_us for r in singles] == [w.t0_us for w in dm.eval_windows(6)] and singles
    rollouts = dm.eval_rollouts(6, steps=4)
    assert rollouts and all(len(r) == 4 for r in rollouts)
    for r in rollouts:
        assert len({w.clip_id for w in r}) == 1
        dt = {b.t0_us - a.t0_us for a, b in zip(r, r[1:], strict=False)}
        assert len(dt) == 1 and dt.pop() > 0  # consecutive windows, one pose step apart


def test_overfit_one_clip_reaches_full_block_acceptance():
    target = make_model(layers=2)
    b = builder_for(target)
    window = clip_windows(target, 1, seed=3)[0]
    torch.manual_seed(0)
    drafter = Drafter(drafter_config_for(target.cfg, block_size=4, num_hidden_layers=1))
    rates = {"lr": 1e-2, "weight_decay": 0.0, "warmup": 1}
    d = default_section("drafter", "drafter", DrafterSection, optimizer=rates)
    module = job.DrafterModule(target, drafter, b, d, total_steps=1, max_new_tokens=16)
    anchor, ctx, labels = module.blocks([[window]])
    opt = torch.optim.Adam(drafter.parameters(), lr=1e-2)
    for _ in range(150):
        loss, _ = module.loss(anchor, ctx, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    ((stats, ceiling),) = closed_loop(target, drafter, b, [[window]], max_new_tokens=16)[0]
    assert ceiling.tau > 3.0  # the CoC is long enough to fill blocks
    assert stats.accepted == ceiling.accepted  # every round as long as a perfect drafter's


def test_offline_cache_reuses_captured_blocks(tmp_path):
    from flashdrive_train.data.hidden_cache import HiddenStateCache

    target = make_model(layers=2)
    b = builder_for(target)
    samples = [[w] for w in clip_windows(target, 3, seed=4)]
    settings = {"target": "t", "taps": [0, 1]}
    d = default_section("drafter", "drafter", DrafterSection)
    module = job.DrafterModule(
        target, Drafter(drafter_config_for(target.cfg, block_size=4)), b, d, total_steps=1, max_new_tokens=6
    )
    module.hidden_cache = HiddenStateCache(tmp_path, settings)
    fresh = module.blocks(samples)
    module.hidden_cache.flush()
    again = job.DrafterModule(target, module.drafter, b, d, total_steps=1, max_new_tokens=6)
    again.hidden_cache = HiddenStateCache(tmp_path, settings)
    assert len(again.hidden_cache) == 3
    again._capture = lambda s: (_ for _ in ()).throw(AssertionError("captured although cached"))
    for x, y in zip(fresh, again.blocks(samples), strict=True):
        assert torch.equal(x, y)
    assert len(HiddenStateCache(tmp_path, {**settings, "taps": [1]})) == 0  # other settings: other folder


def test_the_offline_cache_is_keyed_by_plain_settings(ft_setup, monkeypatch):
    """The cache folder is the fingerprint of plain settings (the drafter section's decode as the
    mapping the YAML holds), so a cache an earlier run captured is found again."""
    _, _, base = ft_setup
    keys = []

    class Recorded(list):
        def __init__(self, root, settings):
            super().__init__()
            self.dir = root
            keys.append(settings)

    monkeypatch.setattr(job, "HiddenStateCache", Recorded)
    dcfg = default_section("drafter", "drafter", DrafterSection, offline_cache="cache")
    drafter = Drafter(drafter_config_for(Base.resolve(base).vla_config, block_size=4))
    job._offline_cache(dcfg, base, "target-fp", drafter, "data-fp")
    (settings,) = keys
    assert settings["decode"] == {"max_new_tokens": 24} and settings["context"] == "full"
    assert json.loads(json.dumps(settings)) == settings  # plain values only: no object named by its repr


def test_job_scores_the_held_out_closed_loop_on_the_context_asked(ft_setup, monkeypatch):
    """A full-context drafter scored on streaming contexts (eval.context=streaming): the job's τ is
    the closed loop over its held-out rollouts of eval.rollout windows, recomputed from the export;
    after fit it runs on the trainer's device (teardown leaves the module on the CPU)."""
    tmp, _, base = ft_setup
    cfg = compose_drafter(tmp, base, "d_eval_streaming", "eval.context=streaming", "eval.rollout=3")
    trainers, scored = [], []
    build_trainer, loop = job.build_trainer, job.closed_loop
    monkeypatch.setattr(
        job, "build_trainer", lambda *a, **k: trainers.append(build_trainer(*a, **k)) or trainers[-1]
    )

    def spy(target, drafter, *args):
        scored.append({next(m.parameters()).device for m in (target, drafter)})
        return loop(target, drafter, *args)

    monkeypatch.setattr(job, "closed_loop", spy)
    result = job.run(cfg)
    assert scored[-1] == {trainers[0].strategy.root_device}
    assert (result["context"], result["eval_context"], result["eval_rollout"]) == ("full", "streaming", 3)
    target_base = Base.resolve(base)
    target_base.check_drafter(result["export"])  # records its target
    target = target_base.load()
    prepared, _ = ensure_prepared(cfg, target.cfg)
    dm = build_datamodule(cfg, prepared, target.cfg, list, l_range=(1, 1))
    ev = cfg.eval
    val = eval_set(cfg, target.cfg, dm).rollouts(ev.windows_per_clip, steps=3)[: ev.max_windows]
    assert {r[-1].clip_id for r in val} <= {"synth-1000000", "synth-1000001"}  # the eval set's clips
    pairs, _, _ = closed_loop(
        target, load_drafter(result["export"]), builder_for(target), val, ev.max_new_tokens
    )
    again = summarize(pairs, cfg.block)
    assert result["windows"] == again["windows"] == 2 and result["clips"] == len({r[-1].clip_id for r in val})
    assert (result["tau"], result["tau_ceiling"]) == (again["tau"], again["tau_ceiling"])


def test_an_unknown_eval_context_is_refused_before_training(ft_setup):
    tmp, _, base = ft_setup
    with pytest.raises(ValueError, match=r"eval.context='prefill': expected one of full, streaming"):
        job.run(compose_drafter(tmp, base, "d_bad_context", "eval.context=prefill"))
    assert not (tmp / "d_bad_context" / "checkpoints").exists()
