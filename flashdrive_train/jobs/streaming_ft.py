"""``streaming_ft``: fine-tune the action expert on the streaming cache (FlashDrive's rollout recipe).

A rollout sample is L consecutive windows of one clip (L drawn per batch). Window 1 is a full prefill,
windows 2..L-1 are streaming steps without gradient, and window L is a streaming step followed by the
frozen VLM's CoC decoding and the expert's flow-matching loss, the only part with gradient. So the
expert learns on exactly the stale cache it will read at inference. Only ``expert``,
``action_in_proj`` and ``action_out_proj`` train and are exported (Alpamayo's names), so the export
overlays the base checkpoint.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig

from ..data.batch import BatchBuilder, VLABatch
from ..data.windows import Window
from ..data.world.coc_grammar import template_of
from ..inference.decode import decode_coc
from ..inference.predict import sample_trajectories
from ..inference.streaming import StreamingState, window_batch
from ..metrics import ade, clip_mean_se, mean_of_clip_means, min_ade, paired_clip_difference, token_accuracy
from ..model.overlay import save_overlay
from ..model.vla import EXPERT_PARTS, AlpamayoVLA, action_positions
from ..progress import track
from ..report import Table, save_figure, show, subplots, write_json, write_markdown
from ..schema import section
from ..schema.sections import DecodeSchema, StreamingEvalSchema, StreamingFTSection
from .base import base_options, checked_base, resolve_base
from .common import start
from .logs import Logged
from .nav_rollouts import evaluate_navigation, guided, navigation_groups, without_navigation
from .runner import fit_evaluate_export
from .sharding import ShardedTraining, unwrap_fsdp
from .train_stats import StepCounts
from .trained_state import TrainedStateOnly
from .training import (
    build_datamodule,
    build_trainer,
    ensure_prepared,
    eval_set,
    param_groups,
    run_steps,
    step_generator,
    warmup_cosine,
)

log = logging.getLogger(__name__)

TRAINED_PARTS = EXPERT_PARTS  # the model parts streaming_ft trains (and exports as overlays)


@dataclass
class Rollout:
    """One batch of rollout samples: per step the windows of every sample, as ``StreamingState.step``
    takes them (step 0 with all frames, later steps with each view's newest frame only). ``others``:
    further groups of the batch's samples, each streamed on its own, whose prompts differ in length
    from ``steps``' (navigation texts of another token length, or none: ``nav_rollouts``)."""

    steps: list[VLABatch]
    others: list[list[VLABatch]] = field(default_factory=list)

    @property
    def L(self) -> int:
        return len(self.steps)

    @property
    def groups(self) -> list[list[VLABatch]]:
        return [self.steps, *self.others]

    def to(self, device: torch.device | str) -> Rollout:  # Lightning moves batches through .to()
        return Rollout([b.to(device) for b in self.steps], [[b.to(device) for b in g] for g in self.others])


class RolloutCollate:
    """``nav_drop``: the share of samples that train without navigation (``nav_rollouts``), on prompts
    that carry it; ``seed`` picks them."""

    def __init__(self, builder: BatchBuilder, nav_drop: float = 0.0, seed: int = 0):
        self.builder, self.nav_drop, self.seed = builder, nav_drop, seed

    def __call__(self, samples: Sequence[list[Window]]) -> Rollout:
        n = len(samples[0])
        groups = [samples]  # without a route span (R1) every sample's prompt has one length
        if self.builder.cfg.route_in_prompt:
            groups = navigation_groups(self.builder, samples, self.nav_drop, self.seed)
        b = [[window_batch(self.builder, [s[k] for s in g], first=k == 0) for k in range(n)] for g in groups]
        return Rollout(b[0], b[1:])


def trained_part(name: str) -> bool:
    """Whether a parameter/state name of the VLA belongs to a part this job trains."""
    return name.split(".", 1)[0] in TRAINED_PARTS


def streaming_cache(model: AlpamayoVLA, rollout: Rollout, decode: DecodeSchema, generator=None):
    """Run a rollout through the frozen VLM: steps 1..L-1 prefill only, step L also decodes the CoC
    (``streaming_ft.decode``). Returns the decoded streaming cache of the last window (no autograd
    graph anywhere)."""
    state = StreamingState(model)
    with torch.no_grad():
        for batch in rollout.steps:
            step = state.step(batch)
        return state.decode(
            step,
            generator=generator,
            temperature=decode.temperature,
            top_p=decode.top_p,
            max_new_tokens=decode.max_new_tokens,
        )


class StreamingFTModule(TrainedStateOnly, ShardedTraining, L.LightningModule):
    """Checkpoints hold the trained parts only (``TrainedStateOnly``): the frozen VLM comes from the
    base, whose fingerprint is ``base_fingerprint``."""

    trained_prefixes = tuple(f"model.{part}." for part in TRAINED_PARTS)

    def __init__(
        self,
        model: AlpamayoVLA,
        cfg: StreamingFTSection,
        total_steps: int,
        seed: int,
        base_fingerprint: str | None = None,
    ):
        super().__init__()
        self.model, self.cfg, self.total_steps, self.seed = model, cfg, total_steps, seed
        self.frozen_from = base_fingerprint
        model.vlm.requires_grad_(False)
        model.vlm.eval()
        model.expert.checkpoint_layers = cfg.activation_checkpointing

    def train(self, mode: bool = True) -> StreamingFTModule:
        super().train(mode)
        self.model.vlm.eval()  # frozen: Lightning's train() calls must not turn dropout etc. back on
        return self

    def training_step(self, rollout: Rollout, batch_idx: int) -> torch.Tensor:
        # a sample is one rollout; its tokens, what each of its L steps fed the VLM
        tokens = sum(int(b.attention_mask.sum()) for group in rollout.groups for b in group)
        n = sum(group[-1].input_ids.shape[0] for group in rollout.groups)
        self.step_counts = StepCounts(n, tokens)
        g = step_generator(self.seed, self.global_step, rollout.steps[-1].actions.device)
        loss = 0.0
        for group in rollout.groups:  # the mean over the batch's samples, one streaming cache per group
            dec = streaming_cache(self.model, Rollout(group), self.cfg.decode, generator=g)
            last = group[-1]
            pos = action_positions(dec.cache.positions, dec.traj_future_start, self.model.n_waypoints)
            noise = torch.randn(last.actions.shape, generator=g, device=last.actions.device)
            t = self.model.flow.sample_t(last.actions.shape[0], generator=g, device=last.actions.device)
            part = self.model.flow_matching_loss(last.actions, dec.cache, pos, dec.visible, noise=noise, t=t)
            loss = part if len(rollout.groups) == 1 else loss + part * (last.actions.shape[0] / n)
        self.log("train/flow", loss, prog_bar=True, batch_size=n)
        self.log("train/L", float(rollout.L), batch_size=n)
        return loss

    def configure_optimizers(self):
        o = self.cfg.optimizer
        groups = param_groups(self.model, o.lr, o.weight_decay, trained_part)
        opt = torch.optim.AdamW(groups, betas=tuple(o.betas), eps=o.eps)
        n, w = run_steps(self, self.total_steps), self.cfg.warmup
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: warmup_cosine(step, 0, n, w))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


# ---------------------------------------------------------------------------------------------
# evaluation: the paper's Table A1 in miniature

SETTINGS = ("full_base", "streaming_base", "streaming_ft")
GAP_SE = 3.0  # a streaming gap counts once it is this many standard errors
# NaN by design, not for want of data: standard errors over one held-out clip, and the recovered
# fraction of a gap within its noise
UNDEFINED_OK = (
    "summary.streaming_gap_se_minade_1",
    "summary.ft_gain_se_minade_1",
    "summary.recovered_fraction_minade_1",
    "summary.sampler_spread_ade_1",  # one sample per window: no second draw to compare
    *(f"summary.{s}_se_minade_1" for s in SETTINGS),
)


def undefined_ok(k: int) -> tuple[str, ...]:
    """``UNDEFINED_OK`` and the standard errors of minADE_k (``eval.num_samples``)."""
    nav = (f"navigation.{p}.minade_1_se" for p in ("with_navigation", "without_navigation", "guided"))
    return (*UNDEFINED_OK, *(f"summary.{s}_se_minade_{k}" for s in SETTINGS), *nav)


@dataclass
class WindowScores:
    """One entry per scored window: each setting's minADE_1, minADE_k and CoC, the window's clip,
    reference CoC ids and template, and its streaming steps since the full prefill; and what streaming
    changes (plan shift, same CoC) against the sampler's own spread."""

    per: dict[str, dict[str, list]] = field(
        default_factory=lambda: {s: {"m1": [], "mk": [], "coc": []} for s in SETTINGS}
    )
    clip_ids: list[str] = field(default_factory=list)
    refs: list[list[int]] = field(default_factory=list)
    templates: list[str | None] = field(default_factory=list)
    since: list[int] = field(default_factory=list)
    shift: list[float] = field(default_factory=list)
    spread: list[float] = field(default_factory=list)
    same_coc: list[float] = field(default_factory=list)

    def selected(self, keep: list[bool]) -> WindowScores:
        """The windows whose ``keep`` is true."""
        return WindowScores(
            per={s: {m: _selected(v, keep) for m, v in r.items()} for s, r in self.per.items()},
            clip_ids=_selected(self.clip_ids, keep),
            refs=_selected(self.refs, keep),
            templates=_selected(self.templates, keep),
            since=_selected(self.since, keep),
            shift=_selected(self.shift, keep),
            spread=_selected(self.spread, keep) if self.spread else [],
            same_coc=_selected(self.same_coc, keep),
        )


@torch.no_grad()
def evaluate_streaming(
    base: AlpamayoVLA,
    tuned: AlpamayoVLA,
    builder: BatchBuilder,
    clips: list[list[Window]],
    eval_cfg: StreamingEvalSchema,
    seed: int,
) -> dict[str, dict[str, float]]:
    """Stream held-out clips in lockstep and score windows after warm-up three ways: full recompute
    with the base expert, streaming with the base expert, streaming with the fine-tuned expert. All
    three see the same noise per (window, sample); the two streaming settings share the CoC."""
    scores = _score_windows(base, tuned, builder, clips, eval_cfg, seed)
    # minADE_1 against streaming steps since the full prefill (step 0 is the full prefill itself:
    # streaming equals full recompute there), then the summary over the steps after warm-up only
    steps = sorted(set(scores.since))
    out: dict[str, Any] = {
        "by_step": {
            "steps": steps,
            **{
                s: [
                    mean_of_clip_means(
                        *_scored_at_step(scores.per[s]["m1"], scores.clip_ids, scores.since, k)
                    )
                    for k in steps
                ]
                for s in SETTINGS
            },
        }
    }
    keep = [k >= eval_cfg.warmup for k in scores.since]
    if not any(keep):  # warmup < steps (the schema's check), but every may skip the steps after it
        raise ValueError(
            f"streaming_ft eval: no scored window after eval.warmup={eval_cfg.warmup} streaming steps "
            f"(eval.steps={len(clips[0])}, eval.every={eval_cfg.every})"
        )
    return {**out, **_summary(scores.selected(keep), eval_cfg.num_samples)}


def _score_windows(
    base: AlpamayoVLA,
    tuned: AlpamayoVLA,
    builder: BatchBuilder,
    clips: list[list[Window]],
    eval_cfg: StreamingEvalSchema,
    seed: int,
) -> WindowScores:
    """Every ``eval.every``-th window of the clips streamed in lockstep, scored in the three settings."""
    base.eval()
    tuned.eval()
    device = next(base.parameters()).device  # batches and noise go to the models' device
    state = StreamingState(base)  # the VLM is frozen: base and tuned share its weights
    k_samples, num_steps = eval_cfg.num_samples, eval_cfg.num_steps
    dec_kw = {"max_new_tokens": eval_cfg.max_new_tokens}
    g = torch.Generator().manual_seed(seed)
    scores = WindowScores()
    per = scores.per
    for k in track(range(len(clips[0])), "streaming_ft: held-out streaming", unit="steps"):
        ws = [c[k] for c in clips]
        step = state.step(state.batch(builder, ws).to(device))
        if k % eval_cfg.every:
            continue
        full = builder(ws, with_coc=False).to(device)  # the full recompute's input, the windows' poses
        noise = torch.randn(len(ws), k_samples, base.n_waypoints, 2, generator=g).to(device)
        stream = state.decode(step, **dec_kw)
        recompute = decode_coc(base, full, **dec_kw)
        plans = {}
        for name, model, dec in (
            ("full_base", base, recompute),
            ("streaming_base", base, stream),
            ("streaming_ft", tuned, stream),
        ):
            xyz = sample_trajectories(model, dec, full.hist_xyz, full.hist_rot, noise, num_steps)
            plans[name] = xyz
            best, first = min_ade(xyz, full.fut_xyz)
            per[name]["m1"] += first.tolist()
            per[name]["mk"] += best.tolist()
            per[name]["coc"] += dec.coc
        # the same noise draw planned from the streamed and the recomputed cache: how far the stale
        # cache moves the plan; two noise draws of one cache: how far the sampler alone moves it
        scores.shift += ade(plans["streaming_base"][:, 0], plans["full_base"][:, 0]).tolist()
        if k_samples > 1:
            scores.spread += ade(plans["full_base"][:, 1], plans["full_base"][:, 0]).tolist()
        scores.same_coc += [float(a == b) for a, b in zip(stream.coc, recompute.coc, strict=True)]
        scores.clip_ids += [w.clip_id for w in ws]
        scores.refs += [builder.coc_ids(w.coc) for w in ws]
        scores.templates += [template_of(w.coc) for w in ws]
        scores.since += [k] * len(ws)
    return scores


def _summary(scores: WindowScores, k_samples: int) -> dict[str, Any]:
    """Each setting's minADE_1, minADE_k and CoC accuracy over ``scores`` (the windows after warm-up),
    and the summary: the streaming gap, the fine-tune's gain, their standard errors."""
    per, clip_ids, refs, templates = scores.per, scores.clip_ids, scores.refs, scores.templates
    shift, spread, same_coc = scores.shift, scores.spread, scores.same_coc
    out: dict[str, Any] = {}
    for name, r in per.items():
        out[name] = {
            "minade_1": mean_of_clip_means(r["m1"], clip_ids),
            f"minade_{k_samples}": mean_of_clip_means(r["mk"], clip_ids),
            "coc_token_accuracy": token_accuracy(r["coc"], refs),
        }
    m1 = {s: per[s]["m1"] for s in SETTINGS}
    gap, gap_se = paired_clip_difference(m1["streaming_base"], m1["full_base"], clip_ids)
    gain, gain_se = paired_clip_difference(m1["streaming_base"], m1["streaming_ft"], clip_ids)
    for name in ("full_base", "streaming_base"):  # the CoC per template (streaming_ft shares streaming's)
        coc = per[name]["coc"]
        out[name]["coc_token_accuracy_by_template"] = {
            t: token_accuracy(
                [c for c, u in zip(coc, templates, strict=True) if u == t],
                [r for r, u in zip(refs, templates, strict=True) if u == t],
            )
            for t in sorted({u for u in templates if u is not None})
        }
    out["summary"] = {
        "windows": len(clip_ids),
        "clips": len(set(clip_ids)),
        "streaming_gap_minade_1": gap,
        "streaming_gap_se_minade_1": gap_se,
        "ft_gain_minade_1": gain,  # streaming_base - streaming_ft
        "ft_gain_se_minade_1": gain_se,
        # a fraction of a gap within its noise is noise: reported only for a gap over GAP_SE standard errors
        "recovered_fraction_minade_1": gain / gap if gap > GAP_SE * gap_se else float("nan"),
        # a stale cache that moves the plan in a direction unrelated to its error costs minADE only
        # to second order (|e + d| - |e| ~ |d|^2 / 2|e| for d orthogonal to the error e)
        "streaming_shift_ade_1": mean_of_clip_means(shift, clip_ids),
        "sampler_spread_ade_1": mean_of_clip_means(spread, clip_ids) if spread else float("nan"),
        "streaming_same_coc": mean_of_clip_means(same_coc, clip_ids),
        # each setting's error bar: the standard error of its mean of per-clip means
        **{
            f"{s}_se_{m}": clip_mean_se(per[s][key], clip_ids)
            for s in SETTINGS
            for m, key in (("minade_1", "m1"), (f"minade_{k_samples}", "mk"))
        },
    }
    return out


def _selected(values: list, keep: list[bool]) -> list:
    """The ``values`` whose ``keep`` is true."""
    return [v for v, ok in zip(values, keep, strict=True) if ok]


def _scored_at_step(values: list[float], clip_ids: list[str], since: list[int], k: int) -> tuple[list, list]:
    """The values and clip ids of the windows scored ``k`` streaming steps after the full prefill."""
    keep = [s == k for s in since]
    return _selected(values, keep), _selected(clip_ids, keep)


def report(result: dict[str, Any], out: Path, k: int) -> Logged:
    s, cols = result["summary"], ["minade_1", f"minade_{k}", "coc_token_accuracy"]
    scored = result.get("eval_set", {}).get("label", "held-out clips")
    title = f"streaming_ft: {s['windows']} windows of {s['clips']} clips, {scored} (mean of per-clip means)"
    table = Table(title, ["setting", *cols])
    for setting in SETTINGS:
        table.add_row(setting, *(f"{result[setting][c]:.3f}" for c in cols))
    note, moved = verdict(s), plan_shift(s)
    show(table, note, moved)
    write_markdown(out / "eval_table.md", table.markdown(), note, moved)
    write_json(out / "eval_table.json", result)
    png = minade_chart(result, k, out / "minade.png")
    curve = minade_by_step_chart(result, out / "minade_by_step.png")
    logged = Logged(tables={"eval_table": table}, images={"minade": png, "minade_by_step": curve})
    full, stream = (
        result[x].get("coc_token_accuracy_by_template", {}) for x in ("full_base", "streaming_base")
    )
    if full:
        per = Table(
            "streaming_ft: greedy CoC exact-token accuracy per template",
            ["template", "full recompute", "streaming"],
        )
        for t in full:
            per.add_row(t, f"{full[t]:.3f}", f"{stream[t]:.3f}")
        show(per)
        logged.tables["coc_by_template"] = per
    if "navigation" in result:  # a guidance-trained base: both conditions, and their blend
        nav = result["navigation"]
        first = next(iter(nav.values()))
        t = Table(
            f"streaming_ft: the fine-tuned expert on the streaming engine, {first['windows']} windows",
            ["prompt", "minade_1", f"minade_{k}"],
        )
        for name, r in nav.items():
            t.add_row(name.replace("_", " "), f"{r['minade_1']:.3f}", f"{r[f'minade_{k}']:.3f}")
        show(t)
        write_markdown(out / "navigation_table.md", t.markdown())
        logged.tables["navigation"] = t
    return logged


def verdict(s: dict[str, Any]) -> str:
    """The paper's property in words: a streaming loss of at least 3 standard errors, and whether the
    fine-tune recovers at least half of it."""
    gap, se = s["streaming_gap_minade_1"], s["streaming_gap_se_minade_1"]
    gain, gain_se = s["ft_gain_minade_1"], s["ft_gain_se_minade_1"]
    head = (
        f"streaming gap in minADE_1: {gap:+.3f} ± {se:.3f} m (paired, standard error over clips); "
        f"fine-tuning gains {gain:+.3f} ± {gain_se:.3f} m, "
    )
    if not gap > GAP_SE * se:
        return head + f"but the gap is within {GAP_SE:g} standard errors: no streaming loss to recover"
    half = "at least half" if gain >= gap / 2 else "less than half"
    return head + f"{s['recovered_fraction_minade_1']:.2f} of the gap: {half} of it recovered"


def plan_shift(s: dict[str, Any]) -> str:
    """How much streaming changes the base expert's plans and CoC, whatever it does to their error."""
    spread = s["sampler_spread_ade_1"]
    scale = f" (a second noise draw moves it {spread:.3f} m)" if math.isfinite(spread) else ""
    return (
        f"streaming moves the base expert's plan {s['streaming_shift_ade_1']:.3f} m ADE from full "
        f"recompute's under the same noise{scale}; the greedy CoC is the same in "
        f"{s['streaming_same_coc']:.0%} of windows"
    )


def minade_chart(result: dict[str, Any], k: int, path: Path) -> Path:
    """minADE_1 and minADE_k of the three settings, each with its standard error over clips (none
    drawn over one clip)."""
    s, metrics = result["summary"], ("minade_1", f"minade_{k}")
    fig, ax = subplots(figsize=(7, 3.8))
    x, width = np.arange(len(SETTINGS)), 0.38
    for i, m in enumerate(metrics):
        se = [s[f"{setting}_se_{m}"] for setting in SETTINGS]
        ax.bar(
            x + (i - 0.5) * width,
            [result[setting][m] for setting in SETTINGS],
            width,
            yerr=[0.0 if math.isnan(e) else e for e in se],
            capsize=4,
            label=f"minADE_{m.split('_')[1]}",
        )
    ax.set_xticks(x, ["full recompute, base", "streaming, base", "streaming, fine-tuned"])
    ax.set(
        ylabel="minADE at 6.4 s (m)",
        title=f"streaming_ft: {s['windows']} windows of {s['clips']} clips (± s.e. over clips)",
    )
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def minade_by_step_chart(result: dict[str, Any], path: Path) -> Path:
    """minADE_1 against streaming steps since the full prefill: full recompute, and streaming with the
    base and the fine-tuned expert (step 0 is the full prefill, where streaming is exact)."""
    curve, s = result["by_step"], result["summary"]
    fig, ax = subplots(figsize=(7, 3.8))
    labels = ("full recompute, base", "streaming, base", "streaming, fine-tuned")
    for setting, label in zip(SETTINGS, labels, strict=True):
        ax.plot(curve["steps"], curve[setting], marker="o", label=label)
    ax.set(
        xlabel="streaming steps since the full prefill",
        ylabel="minADE_1 at 6.4 s (m)",
        title=f"streaming_ft: minADE_1 by streaming step, {s['clips']} held-out clips",
    )
    ax.legend()
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------


def run(cfg: DictConfig) -> dict[str, Any]:
    start(cfg)
    L.seed_everything(cfg.seed, workers=True)
    base_dir = resolve_base(cfg)
    # base and dataset are checked (and the data prepared) before any weight is read
    base_checkpoint = checked_base(cfg, base_dir)
    prepared_dir, prep = ensure_prepared(cfg, base_checkpoint.vla_config)
    fingerprint = base_checkpoint.fingerprint  # of the weights loaded now, recorded in the export
    model = base_checkpoint.load(**base_options(cfg), keep_fp32=TRAINED_PARTS)  # fp32 masters
    tokenizer = base_checkpoint.tokenizer()
    log.info("streaming_ft: base %s (%s)", base_dir, fingerprint)
    ft = section(cfg, "streaming_ft", StreamingFTSection)
    eval_cfg = section(cfg, "eval", StreamingEvalSchema)
    builder = BatchBuilder(model, tokenizer)
    collate = RolloutCollate(builder, ft.nav_drop if guided(model) else 0.0, cfg.seed)
    dm = build_datamodule(cfg, prepared_dir, model.cfg, collate, l_range=tuple(ft.rollout))
    held_out_set = eval_set(cfg, model.cfg, dm)  # prepared now: a bad eval_data fails before training
    trainer = build_trainer(cfg)
    total = trainer.max_steps  # -1 for epoch-based runs: estimated once the trainer is attached
    module = StreamingFTModule(model, ft, total, cfg.seed, fingerprint)

    def held_out() -> dict[str, Any]:
        unwrap_fsdp(module, module.full_trained_state)  # the trained parts whole again, for eval and export
        # on the training device: Lightning's teardown has moved the trained model to the CPU
        device = trainer.strategy.root_device
        base = base_checkpoint.load(**base_options(cfg), device=device)
        clips = held_out_set.clips(eval_cfg.steps, eval_cfg.max_clips)
        # the clips stream in lockstep, one slot layout for all: route texts of other lengths cannot
        # share it, so the streaming gap is measured without navigation and navigation apart, below
        plain = without_navigation(clips) if model.cfg.route_in_prompt else clips
        result = evaluate_streaming(base, model.to(device), builder, plain, eval_cfg, cfg.seed)
        if guided(model):
            result["navigation"] = evaluate_navigation(model, builder, clips, eval_cfg, cfg.seed)
        return {**result, "eval_set": held_out_set.info()}

    return fit_evaluate_export(
        cfg,
        trainer,
        module,
        {"datamodule": dm},
        job="streaming_ft",
        evaluate=held_out,
        report=lambda metrics, out: report(metrics, out, eval_cfg.num_samples),
        write_model=lambda d: save_overlay(model, d),
        parent=base_dir,
        data_fingerprint=prep["fingerprint"],
        metadata={"overlays": list(TRAINED_PARTS), "base_fingerprint": fingerprint},
        undefined_ok=undefined_ok(eval_cfg.num_samples),
    )
