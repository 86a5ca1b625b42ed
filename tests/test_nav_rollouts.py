"""streaming_ft on prompts with navigation: a rollout takes its last window's route text at every step
(exact: frames never read the tail, which each step recomputes), samples of other route lengths
stream in groups, a share of them drops navigation on a guidance-trained base, and the report scores
the fine-tuned expert with navigation, without it and guided."""

import dataclasses

import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.streaming import StreamingState
from flashdrive_train.jobs import streaming_ft
from flashdrive_train.jobs.nav_rollouts import drops_navigation, evaluate_navigation, navigation_groups
from flashdrive_train.schema import default_section
from flashdrive_train.schema.sections import StreamingEvalSchema, StreamingFTSection

NAVS = ("Turn left in 40m", "Bear left in 30m", "Bear right in 20m")  # one token a word: one length


def guided_model(layers: int = 2):
    model = make_model(layers, model_type="alpamayo1_5")
    diffusion = dataclasses.replace(model.cfg.diffusion, use_classifier_free_guidance=True)
    model.cfg = dataclasses.replace(model.cfg, diffusion=diffusion)
    return model


def test_the_last_windows_route_text_at_every_step_leaves_the_same_cache():
    """contract: streaming windows with their own route texts, or all with the last window's, gives the
    same logits at the last step, bit for bit, in a model deep enough for stale frames."""
    model = make_model(2, model_type="alpamayo1_5")
    b = builder_for(model)
    ws = [dataclasses.replace(w, nav_text=n) for w, n in zip(clip_windows(model, 3), NAVS, strict=True)]
    last = [dataclasses.replace(w, nav_text=NAVS[-1]) for w in ws]
    outs = []
    for windows in (ws, last):
        state = StreamingState(model)
        for w in windows:
            logits = state.step(state.batch(b, [w])).logits
        assert state.steps == 3  # streamed: the texts share one length
        outs.append(logits)
    assert torch.equal(outs[0], outs[1])


def test_samples_group_by_route_length_and_a_share_drops_navigation():
    model = guided_model()
    b = builder_for(model)
    base = clip_windows(model, 2)
    samples = []
    for i, nav in enumerate(["Turn left in 40m", "Continue straight", "Bear right in 20m", None]):
        samples.append([dataclasses.replace(w, nav_text=nav, t0_us=w.t0_us + i) for w in base])
    groups = navigation_groups(b, samples, 0.0, seed=0)
    assert [[s[-1].nav_text for s in g] for g in groups] == [
        ["Turn left in 40m", "Bear right in 20m"],
        ["Continue straight"],
        [None],
    ]
    assert all(w.nav_text == s[-1].nav_text for g in groups for s in g for w in s)
    many = [dataclasses.replace(base[-1], t0_us=t) for t in range(2000)]
    share = sum(drops_navigation(0, w, 0.5) for w in many) / len(many)
    assert 0.45 < share < 0.55 and not any(drops_navigation(0, w, 0.0) for w in many)
    assert [drops_navigation(1, w, 0.5) for w in many[:50]] == [
        drops_navigation(1, w, 0.5) for w in many[:50]
    ]


def test_a_batch_of_two_route_lengths_streams_in_two_groups():
    """A batch whose route texts differ in token length streams as two groups (one slot layout each)
    into one loss that reaches the expert; a collate that drops navigation from every sample leaves one
    group of prompts without the span."""
    model = guided_model()
    b = builder_for(model)
    ws = clip_windows(model, 3)
    samples = [
        [dataclasses.replace(w, nav_text=nav, t0_us=w.t0_us + i) for w in ws]
        for i, nav in enumerate(["Turn left in 40m", "Continue straight", "Bear left in 30m"])
    ]
    rollout = streaming_ft.RolloutCollate(b)(samples)
    assert [g[-1].input_ids.shape[0] for g in rollout.groups] == [2, 1]
    decode = {"temperature": 0.0, "top_p": 1.0, "max_new_tokens": 3}
    ft = default_section("streaming_ft", "streaming_ft", StreamingFTSection, decode=decode)
    module = streaming_ft.StreamingFTModule(model, ft, total_steps=1, seed=0)
    loss = module.training_step(rollout, 0)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in model.expert.parameters())
    dropped = streaming_ft.RolloutCollate(b, nav_drop=1.0)(samples)
    assert not dropped.others and dropped.steps[-1].input_ids.shape[1] < rollout.steps[-1].input_ids.shape[1]


def test_the_report_scores_the_expert_with_and_without_navigation_and_guided():
    """With navigation and without it differ (the text moves this model's plans); guided at the
    checkpoint's weight 1 is the with-navigation plan."""
    model = guided_model()
    b = builder_for(model)
    clips = [
        [dataclasses.replace(w, nav_text=NAVS[0]) for w in clip_windows(model, 3, seed=s)] for s in (0, 1)
    ]
    cfg = default_section(
        "streaming_ft", "eval", StreamingEvalSchema, num_samples=2, max_new_tokens=3, warmup=1, num_steps=4
    )
    out = evaluate_navigation(model, b, clips, cfg, seed=0)
    assert set(out) == {"with_navigation", "without_navigation", "guided"}
    assert out["with_navigation"]["windows"] == 4
    assert out["guided"]["minade_1"] == out["with_navigation"]["minade_1"]
    assert out["without_navigation"]["minade_1"] != out["with_navigation"]["minade_1"]
