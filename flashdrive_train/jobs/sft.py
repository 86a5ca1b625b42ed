"""``sft``: Alpamayo's two supervised stages on the tiny stand-in, in one Lightning run.

Stage 1 (the first ``sft.stage1_fraction`` of ``trainer.max_steps``) trains the VLM with
cross-entropy on the assistant turn: the CoC, ``<|cot_end|>``, ``<|traj_future_start|>`` and the
discrete future path (64 x (acceleration, curvature) ``<i*>`` tokens + ``<|traj_future_end|>``).
Stage 2 freezes the VLM (eval mode, no grad) and trains the expert and its projections with the
flow-matching loss over the VLM's KV cache of the prompt through ``<|traj_future_start|>``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from omegaconf import DictConfig

from ..data.batch import IGNORE, BatchBuilder, VLABatch
from ..data.windows import Window
from ..data.world.coc_grammar import template_of
from ..data.world.tokenizer import build_tiny_tokenizer
from ..inference.baselines import constant_velocity
from ..inference.predict import Prediction, predict
from ..metrics import ade, clip_mean_se, mean_of_clip_means, min_ade, token_accuracy
from ..model.checkpoint import save_vla
from ..model.hf_vlm import HF_VLM_DIR, read_chat_template, write_hf_vlm
from ..model.kv_cache import KVCache
from ..model.vla import EXPERT_PARTS, AlpamayoVLA, action_positions
from ..progress import track
from ..report import Table, save_figure, show, subplots
from ..schema import section
from ..schema.sections import SftEvalSchema, SftExportSchema, SftSection
from .common import start, vla_config
from .logs import Logged
from .runner import fit_evaluate_export
from .train_stats import StepCounts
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


def vlm_cache(model: AlpamayoVLA, batch: VLABatch) -> tuple[KVCache, torch.Tensor, torch.Tensor]:
    """The frozen VLM's cache of each prompt through <|traj_future_start|>, the action positions and
    the cache slots the expert may read."""
    T = int(batch.traj_future_start.max()) + 1  # nothing after tfs is read: skip computing it
    # room for the expert's action tokens: a no-grad read (sampling) writes them past the prompt
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, T + model.n_waypoints)
    with torch.no_grad():
        model.vlm(
            batch.input_ids[:, :T],
            batch.pixel_values,
            batch.image_grid_thw,
            attention_mask=batch.attention_mask[:, :T],
            cache=cache,
        )
    pos = action_positions(cache.positions, batch.traj_future_start, model.n_waypoints)
    return cache, pos, batch.prefix_visible[:, :T]


def assistant_targets(batch: VLABatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Next-token labels [B, T-1] (for logits[:, :-1]) and the masks of the CoC span (through
    <|traj_future_start|>) and of the discrete future path after it."""
    labels = batch.labels[:, 1:]
    pos = torch.arange(1, batch.labels.shape[1], device=labels.device)[None]
    supervised = labels != IGNORE
    coc = supervised & (pos <= batch.traj_future_start[:, None])
    return labels, coc, supervised & ~coc


def assistant_ce(logits: torch.Tensor, batch: VLABatch) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Next-token cross-entropy over the CoC span (through <|traj_future_start|>) and, when present,
    over the discrete future path after it."""
    labels, coc, fut = assistant_targets(batch)
    per_tok = F.cross_entropy(
        logits[:, :-1].transpose(1, 2).float(), labels, ignore_index=IGNORE, reduction="none"
    )
    ce_coc = per_tok[coc].mean()
    return ce_coc, (per_tok[fut].mean() if bool(fut.any()) else None)


def find_unused_parameters(trainer: L.Trainer) -> None:
    """Under DDP, have it look for the parameters a step leaves without gradients: stage 1 never runs
    the expert and stage 2 runs the VLM without grad, so the set of used parameters changes at the
    boundary, which a static graph cannot express and DDP's default refuses at the first step. What
    ``strategy=ddp_find_unused_parameters_true`` does, for whichever DDP strategy the config names
    (set before fit wraps the model). Unused parameters keep no gradient, so AdamW skips them as it
    does in one process (its step counts per stage)."""
    from lightning.pytorch.strategies import DDPStrategy

    if isinstance(trainer.strategy, DDPStrategy):
        trainer.strategy._ddp_kwargs["find_unused_parameters"] = True


class SFTModule(L.LightningModule):
    def __init__(self, model: AlpamayoVLA, sft: SftSection, max_steps: int, seed: int):
        super().__init__()
        self.model, self.sft, self.seed = model, sft, seed
        self.max_steps = max_steps  # trainer.max_steps; <= 0: an epoch-based run, counted at fit time
        self._split(max_steps if max_steps > 0 else 0)

    def _split(self, total_steps: int) -> None:
        self.total_steps = total_steps
        self.stage1_steps = int(round(self.sft.stage1_fraction * total_steps))

    @property
    def stage(self) -> int:
        return 1 if self.global_step < self.stage1_steps else 2

    def train(self, mode: bool = True) -> SFTModule:
        super().train(mode)
        if self.stage == 2:  # Lightning calls train() every epoch: the frozen VLM stays in eval
            self.model.vlm.eval()
        return self

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        frozen = self.stage == 2
        self.model.vlm.requires_grad_(not frozen)
        if frozen:
            self.model.vlm.eval()

    def training_step(self, batch: VLABatch, batch_idx: int) -> torch.Tensor:
        self.step_counts = StepCounts(batch.input_ids.shape[0], int(batch.attention_mask.sum()))
        if self.stage == 1:
            logits = self.model.vlm(
                batch.input_ids, batch.pixel_values, batch.image_grid_thw, attention_mask=batch.attention_mask
            ).logits
            ce_coc, ce_future = assistant_ce(logits, batch)
            # each part a mean over its own tokens: the ~20 CoC tokens would otherwise drown among
            # the 129 discrete future tokens
            loss = ce_coc + (self.sft.future_loss_weight * ce_future if ce_future is not None else 0.0)
            self.log("train/ce", loss, prog_bar=True)
            self.log("train/ce_coc", ce_coc)
            if ce_future is not None:
                self.log("train/ce_future", ce_future)
        else:
            cache, pos, visible = vlm_cache(self.model, batch)
            g = step_generator(self.seed, self.global_step, batch.actions.device)
            noise = torch.randn(batch.actions.shape, generator=g, device=batch.actions.device)
            t = self.model.flow.sample_t(batch.actions.shape[0], generator=g, device=batch.actions.device)
            loss = self.model.flow_matching_loss(batch.actions, cache, pos, visible, noise=noise, t=t)
            self.log("train/flow", loss, prog_bar=True)
        self.log("train/stage", float(self.stage))
        return loss

    def configure_optimizers(self):
        s1, s2 = self.sft.stage1, self.sft.stage2
        vlm = param_groups(self.model.vlm, s1.lr, s1.weight_decay)
        expert = param_groups(
            self.model, s2.lr, s2.weight_decay, lambda n: n.split(".", 1)[0] in EXPERT_PARTS
        )
        opt = torch.optim.AdamW(vlm + expert, betas=(0.9, 0.95))
        self._split(run_steps(self, self.max_steps))  # the stage split and schedules of this run's steps
        n1, n2 = self.stage1_steps, self.total_steps - self.stage1_steps
        stage1 = lambda step: warmup_cosine(step, 0, n1, s1.warmup)  # noqa: E731
        stage2 = lambda step: warmup_cosine(step, n1, n2, s2.warmup)  # noqa: E731
        sched = torch.optim.lr_scheduler.LambdaLR(opt, [stage1] * len(vlm) + [stage2] * len(expert))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


FRONT_CAMERA = "camera_front_wide_120fov"  # the frame under each drawn trajectory, when the window has it


@torch.no_grad()
def evaluate(
    model: AlpamayoVLA,
    builder: BatchBuilder,
    windows,
    eval_cfg: SftEvalSchema,
    seed: int,
    examples: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """minADE_1 / minADE_6 at 6.4 s (mean of per-clip means, with standard errors over clips), the
    constant-velocity baseline on the same windows, greedy CoC exact-token accuracy, overall and per
    CoC template (the synthetic world's; windows whose CoC no template renders are in the overall
    figure only). ``examples`` receives the first ``eval.plot_windows`` windows' front frame, poses
    and samples for the report."""
    model.eval()
    g = torch.Generator().manual_seed(seed)
    m1, mk, cv, clips, coc_pred, coc_ref, templates = [], [], [], [], [], [], []
    bs = eval_cfg.batch_size
    for i in track(range(0, len(windows), bs), "sft: held-out evaluation", unit="batches"):
        chunk = windows[i : i + bs]
        p = predict(
            model,
            builder,
            chunk,
            num_samples=eval_cfg.num_samples,
            num_steps=eval_cfg.num_steps,
            max_new_tokens=eval_cfg.max_new_tokens,
            generator=g,
        )
        best, first = min_ade(p.xyz, p.fut_xyz)
        cv_ade = ade(constant_velocity(p.hist_xyz, p.fut_xyz.shape[1]), p.fut_xyz)
        mk += best.tolist()
        m1 += first.tolist()
        cv += cv_ade.tolist()
        clips += p.clip_ids
        coc_pred += p.coc
        coc_ref += p.reference_coc
        templates += [template_of(w.coc) for w in chunk]
        if examples is not None:
            wanted = eval_cfg.plot_windows - len(examples)
            examples += [example(w, p, j, float(first[j])) for j, w in enumerate(chunk[: max(0, wanted)])]
    k = eval_cfg.num_samples
    by_template = {
        key: token_accuracy(
            [c for c, t in zip(coc_pred, templates, strict=True) if t == key],
            [c for c, t in zip(coc_ref, templates, strict=True) if t == key],
        )
        for key in sorted({t for t in templates if t is not None})
    }
    return {
        "minade_1": mean_of_clip_means(m1, clips),
        f"minade_{k}": mean_of_clip_means(mk, clips),
        "cv_ade": mean_of_clip_means(cv, clips),
        # standard errors of those means over clips (NaN below 2 clips)
        "minade_1_se": clip_mean_se(m1, clips),
        f"minade_{k}_se": clip_mean_se(mk, clips),
        "cv_ade_se": clip_mean_se(cv, clips),
        "coc_token_accuracy": token_accuracy(coc_pred, coc_ref),
        **(
            {
                "coc_token_accuracy_by_template": by_template,
                "windows_by_template": {key: templates.count(key) for key in by_template},
            }
            if by_template
            else {}
        ),
        "windows": len(windows),
        "clips": len(set(clips)),
    }


def example(w: Window, p: Prediction, j: int, ade_1: float) -> dict[str, Any]:
    """What the report draws of row ``j``: the front camera's frame at t0, the poses and samples."""
    view = w.cameras.index(FRONT_CAMERA) if FRONT_CAMERA in w.cameras else 0
    return {
        "title": f"{w.clip_id} t0={w.t0_us / 1e6:.1f}s ADE_1 {ade_1:.2f} m",
        "camera": w.cameras[view],
        "frame": w.frames[view, -1],
        "hist": p.hist_xyz[j].cpu().numpy(),
        "truth": p.fut_xyz[j].cpu().numpy(),
        "samples": p.xyz[j].cpu().numpy(),
    }


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    L.seed_everything(cfg.seed, workers=True)
    model_cfg = vla_config(cfg)
    prepared_dir, prep = ensure_prepared(cfg, model_cfg)
    # the tiny backbone's tokenizer folder, then Alpamayo's tokens: the way a real backbone's are added
    tokenizer = build_tiny_tokenizer(model_cfg, out / "backbone")
    sft = section(cfg, "sft", SftSection)
    eval_cfg = section(cfg, "eval", SftEvalSchema)
    export = section(cfg, "export", SftExportSchema)
    # export.hf_vlm: read before training, so a backbone without a template fails before any work
    chat_template = read_chat_template(out / "backbone") if export.hf_vlm else None
    model = AlpamayoVLA(model_cfg)
    builder = BatchBuilder(model, tokenizer, future_tokens=sft.future_tokens)
    dm = build_datamodule(cfg, prepared_dir, model_cfg, lambda items: builder([w[0] for w in items]))
    held_out_set = eval_set(cfg, model_cfg, dm)  # prepared now: a bad eval_data fails before training
    trainer = build_trainer(cfg)
    find_unused_parameters(trainer)
    module = SFTModule(model, sft, trainer.max_steps, cfg.seed)

    examples: list[dict[str, Any]] = []

    def held_out() -> dict[str, Any]:
        model.to(trainer.strategy.root_device)  # Lightning's teardown has moved it to the CPU
        windows = held_out_set.windows(eval_cfg.max_windows_per_clip)[: eval_cfg.max_windows]
        return {
            **evaluate(model, builder, windows, eval_cfg, cfg.seed, examples),
            "eval_set": held_out_set.info(),
        }

    def write(d: Path) -> None:
        save_vla(model, d)
        tokenizer.save(str(d / "tokenizer.json"))
        if chat_template is not None:  # the VLM for transformers / vLLM too
            write_hf_vlm(model.vlm, tokenizer, model_cfg.image, d / HF_VLM_DIR, chat_template=chat_template)

    return fit_evaluate_export(
        cfg,
        trainer,
        module,
        {"datamodule": dm},
        job="sft",
        evaluate=held_out,
        report=lambda metrics, out: report(metrics, out, examples),
        write_model=write,
        parent=None,
        data_fingerprint=prep["fingerprint"],
        undefined_ok=undefined_ok(eval_cfg.num_samples),
    )


def undefined_ok(k: int) -> tuple[str, ...]:
    """Standard errors over one clip are NaN by design (``eval.max_windows`` may keep one clip)."""
    return ("minade_1_se", f"minade_{k}_se", "cv_ade_se")


def report(metrics: dict[str, Any], out: Path, examples: list[dict[str, Any]] = ()) -> Logged:
    scored = metrics.get("eval_set", {}).get("label", "held-out windows")
    title = f"sft: {scored} (mean of per-clip means ± standard error over clips)"
    table = Table(title, ["metric", "value"])
    # minADE_K follows eval.num_samples
    minade = [k for k in metrics if k.startswith("minade_") and k[len("minade_") :].isdigit()]
    for k in [*minade, "cv_ade", "coc_token_accuracy", "windows", "clips"]:
        if k in metrics:
            v, se = metrics[k], metrics.get(f"{k}_se")
            text = f"{v:.3f}" if isinstance(v, float) else str(v)
            table.add_row(k, text + (f" ± {se:.3f}" if isinstance(se, float) and math.isfinite(se) else ""))
    show(table)
    logged = Logged(tables={"eval": table})
    if examples:
        logged.images["trajectories"] = trajectory_figure(examples, out / "trajectories.png")
    by_template = metrics.get("coc_token_accuracy_by_template")
    if by_template:
        counts = metrics["windows_by_template"]
        per = Table("sft: CoC exact-token accuracy per template", ["template", "windows", "accuracy"])
        for key, acc in by_template.items():
            per.add_row(key, str(counts[key]), f"{acc:.3f}")
        logged.tables["coc_by_template"] = per
        logged.images["coc_by_template"] = template_figure(
            by_template, counts, metrics["coc_token_accuracy"], out / "coc_by_template.png"
        )
    return logged


def trajectory_figure(examples: list[dict[str, Any]], path: Path) -> Path:
    """Per window: its front frame at t0 above the bird's-eye view (ego frame at t0, x forward, left
    to the left) of the history, the true future and the samples (sample 0, minADE_1's, in bold)."""
    fig, axes = subplots(2, len(examples), figsize=(3.2 * len(examples), 6.4), squeeze=False)
    for (img, bev), ex in zip(axes.T, examples, strict=True):
        img.imshow(ex["frame"])
        img.set_title(f"{ex['title']}\n{ex['camera']}", fontsize=7)
        img.axis("off")
        for i, xyz in enumerate(ex["samples"]):
            style = {"lw": 2.0, "alpha": 1.0} if i == 0 else {"lw": 0.8, "alpha": 0.5}
            bev.plot(-xyz[:, 1], xyz[:, 0], color="tab:orange", **style)
        bev.plot(-ex["truth"][:, 1], ex["truth"][:, 0], color="black", lw=2.0, label="true 6.4 s")
        bev.plot(-ex["hist"][:, 1], ex["hist"][:, 0], color="tab:gray", lw=2.0, ls="--", label="history")
        bev.plot([], [], color="tab:orange", label="predicted")
        bev.set(xlabel="right (m)", ylabel="forward (m)", aspect="equal", adjustable="datalim")
        bev.grid(alpha=0.3)
    axes[1, 0].legend(fontsize=7, loc="best")
    return save_figure(fig, path)


def template_figure(
    by_template: dict[str, float], windows: dict[str, int], overall: float, path: Path
) -> Path:
    """CoC exact-token accuracy per template (its held-out windows in brackets), with the overall
    (pooled) accuracy as a line."""
    keys = list(by_template)
    fig, ax = subplots(figsize=(7, 0.28 * len(keys) + 1.6))
    ax.barh([f"{k} ({windows[k]})" for k in keys], [by_template[k] for k in keys], color="tab:blue")
    ax.axvline(overall, color="black", ls="--", lw=1, label=f"all windows {overall:.3f}")
    ax.invert_yaxis()
    ax.set(xlabel="CoC exact-token accuracy (held-out)", xlim=(0, 1.0))
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(loc="lower right")
    return save_figure(fig, path)
