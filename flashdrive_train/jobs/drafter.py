"""``drafter``: train a DFlash drafter from the frozen target's hidden states (FlashDrive's DFlash recipe).

Per step, for a batch of windows the frozen target (1) greedily decodes its own CoC, as it is served,
and (2) runs one teacher-forced forward over prompt + that CoC + ``<|cot_end|>``, from which the
tapped layers' hidden states are captured (online: nothing is written to disk). Every CoC token is an
anchor: context = the tapped states of the ``context_len`` tokens before it, block input = [anchor,
MASK x (B-1)], labels = the next B-1 tokens (through ``<|cot_end|>``), cross-entropy weighted
exp(-(k-1)/gamma) over block positions k >= 1. Validation drafts and verifies closed-loop against the
frozen target on held-out windows; the best checkpoint is the one with the highest τ. Capture and the
closed loop are inference (``inference/capture.py``, ``inference/closed_loop.py``); this module is the
LightningModule and the job.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig
from torch.utils.checkpoint import checkpoint
from torch.utils.data import DataLoader

from ..data.batch import IGNORE, BatchBuilder
from ..data.datamodule import DrivingDataModule
from ..data.hidden_cache import HiddenStateCache
from ..data.windows import Window
from ..inference.capture import capture, capture_streaming
from ..inference.closed_loop import closed_loop, summarize
from ..inference.speculative import SpecStats
from ..model.drafter import Drafter, drafter_config_for, save_drafter
from ..model.provenance import read_export_metadata
from ..model.vla import AlpamayoVLA
from ..report import Table, pm, save_figure, show, subplots, write_json
from ..schema import section
from ..schema.sections import DrafterEvalSchema, DrafterSection
from .base import base_options, checked_base, resolve_base
from .common import start
from .logs import Logged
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


def default_gamma(block: int) -> float:
    """DFlash's recommendation: 4 for block 8, 7 for block 16; block/2 otherwise."""
    return {8: 4.0, 16: 7.0}.get(block, block / 2)


def position_weights(block: int, gamma: float) -> torch.Tensor:
    """[B-1] weights of block positions k = 1..B-1: exp(-(k-1)/gamma) (position 0 is the anchor)."""
    return torch.exp(-torch.arange(block - 1, dtype=torch.float32) / gamma)


def make_blocks(ids: torch.Tensor, feats: torch.Tensor, first: int, last: int, block: int, context_len: int):
    """Training blocks of one sequence: anchors first..last-1 (CoC tokens), each with the features of
    the ``context_len`` tokens before it and labels ids[a+1 : a+block] up to ``last`` (cot_end)."""
    anchors = torch.arange(first, last)
    ctx = torch.stack([feats[a - context_len : a] for a in anchors.tolist()])
    labels = torch.full((len(anchors), block - 1), IGNORE, dtype=torch.long, device=ids.device)
    for i, a in enumerate(anchors.tolist()):
        n = min(block - 1, last - a)
        labels[i, :n] = ids[a + 1 : a + 1 + n]
    return ids[anchors], ctx, labels


def sample_anchors(
    parts: Sequence[tuple[torch.Tensor, ...]], k: int | None, generator: torch.Generator
) -> list[tuple[torch.Tensor, ...]]:
    """``k`` blocks of each window's (SpecForge's ``num_anchors``), drawn uniformly without
    replacement and kept in anchor order; all of a window's blocks where it has ``k`` or fewer, and
    every block when ``k`` is None. ``parts``: per window the tensors of ``make_blocks``, block-major."""
    out = []
    for part in parts:
        n = len(part[0])
        if k is None or n <= k:
            out.append(tuple(part))
            continue
        keep = torch.randperm(n, generator=generator)[:k].sort().values
        out.append(tuple(t[keep] for t in part))
    return out


def weighted_block_ce(
    hidden: torch.Tensor,
    lm_head: torch.nn.Module,
    labels: torch.Tensor,
    weights: torch.Tensor,
    chunk: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The prefix-weighted cross-entropy of blocks whose hidden states are ``hidden`` [N, blk-1, H]
    (labels [N, blk-1], IGNORE where past cot_end; ``weights`` [blk-1]), and the accuracy per block
    position. With ``chunk``, ``chunk`` blocks at a time, each chunk's head, logits and cross-entropy
    recomputed in backward (``torch.utils.checkpoint``): only one chunk's [chunk, blk-1, vocab] logits
    ever exist, and loss and gradients equal the unchunked ones up to summation order."""
    valid = labels != IGNORE
    w = weights[None] * valid

    def terms(h: torch.Tensor, y: torch.Tensor, wy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = lm_head(h.to(lm_head.weight.dtype))
        ce = F.cross_entropy(logits.transpose(1, 2).float(), y, ignore_index=IGNORE, reduction="none")
        hits = (logits.argmax(-1) == y).float().sum(0)  # an IGNORE label equals no argmax
        return (ce * wy).sum(), hits

    if chunk is None:
        total, hits = terms(hidden, labels, w)
    else:
        parts = [
            checkpoint(
                terms, hidden[i : i + chunk], labels[i : i + chunk], w[i : i + chunk], use_reentrant=False
            )
            for i in range(0, hidden.shape[0], chunk)
        ]
        total = torch.stack([p[0] for p in parts]).sum()
        hits = torch.stack([p[1] for p in parts]).sum(0)
    return total / w.sum().clamp_min(1e-8), hits / valid.sum(0).clamp_min(1)


class DrafterModule(TrainedStateOnly, ShardedTraining, L.LightningModule):
    trained_prefixes = ("drafter.",)  # checkpoints hold the drafter only, not the frozen target

    def __init__(
        self,
        target: AlpamayoVLA,
        drafter: Drafter,
        builder: BatchBuilder,
        cfg: DrafterSection,
        total_steps: int,
        max_new_tokens: int,
        seed: int = 0,
    ):
        super().__init__()
        self.target, self.drafter, self.builder, self.cfg = target, drafter, builder, cfg
        self.total_steps, self.max_new_tokens, self.seed = total_steps, max_new_tokens, seed
        drafter.checkpoint_layers = cfg.activation_checkpointing
        target.requires_grad_(False)
        target.eval()
        gamma = cfg.gamma or default_gamma(drafter.cfg.block_size)
        self.register_buffer("weights", position_weights(drafter.cfg.block_size, gamma), persistent=False)
        self.val_stats: list[tuple[SpecStats, SpecStats]] = []
        self.hidden_cache: HiddenStateCache | None = None  # set by run() when drafter.offline_cache is
        self.best_tau_checkpoint: ModelCheckpoint | None = None  # set by run(): the val/tau top-1
        self.carried_best: dict[str, Any] | None = None  # the best τ before a resume (its checkpoint)

    def train(self, mode: bool = True) -> DrafterModule:
        super().train(mode)
        self.target.eval()  # frozen, always
        return self

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint["drafter_config"] = dataclasses.asdict(self.drafter.cfg)
        checkpoint["best_tau"] = self.best_tau()

    def best_tau(self) -> dict[str, Any] | None:
        """``{"path", "score"}`` of the best-τ checkpoint so far, across resumes: Lightning's
        ModelCheckpoint forgets the best score of a run resumed into another run dir, so a resume
        would pick its best among its own validations only. On a tie the earlier one wins, as
        ModelCheckpoint's own choice does."""
        cb = self.best_tau_checkpoint
        own = None
        if cb is not None and cb.best_model_path and cb.best_model_score is not None:
            own = {"path": cb.best_model_path, "score": float(cb.best_model_score)}
        found = [c for c in (self.carried_best, own) if c is not None and Path(c["path"]).is_file()]
        return max(found, key=lambda c: c["score"]) if found else None

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A resume must continue the same drafter: the weights would load into another block size or
        tap set, and silently train a mix."""
        super().on_load_checkpoint(checkpoint)  # the target it was trained against
        self.carried_best = checkpoint.get("best_tau")
        saved = checkpoint.get("drafter_config") or {}
        for key in ("block_size", "target_layer_ids", "context_len", "num_hidden_layers"):
            if key in saved and saved[key] != getattr(self.drafter.cfg, key):
                name = {
                    "block_size": "block",
                    "target_layer_ids": "drafter.target_layer_ids",
                    "context_len": "drafter.context_len",
                    "num_hidden_layers": "drafter.num_hidden_layers",
                }[key]
                raise ValueError(
                    f"ckpt_path: the checkpoint is of a drafter with {key}={saved[key]}, but this run has "
                    f"{name}={getattr(self.drafter.cfg, key)}; "
                    f"resume with {name}={saved[key]} or start a new run"
                )

    def blocks(self, samples: Sequence[Sequence[Window]]):
        """Training blocks of a batch of rollout samples (the last window of each is captured), from
        the offline cache where it has them."""
        keys = [(s[-1].clip_id, int(s[0].t0_us), int(s[-1].t0_us)) for s in samples]
        cache = self.hidden_cache
        todo = [i for i, k in enumerate(keys) if cache is None or cache.get(k) is None]
        fresh = dict(zip(todo, self._capture([samples[i] for i in todo]), strict=True)) if todo else {}
        if cache is not None:
            for i, part in fresh.items():
                cache.put(keys[i], *part)
        parts = [fresh[i] if i in fresh else cache.get(k) for i, k in enumerate(keys)]
        # anchors drawn from (seed, step): a resumed run trains on the same blocks
        parts = sample_anchors(parts, self.cfg.num_anchors, step_generator(self.seed, self.global_step))
        return tuple(torch.cat(p) for p in zip(*parts, strict=True))

    def _capture(self, samples: Sequence[Sequence[Window]]) -> list[tuple[torch.Tensor, ...]]:
        d = self.drafter.cfg
        if self.cfg.context == "streaming":
            ids, feats, first, ends = capture_streaming(
                self.target, self.builder.on(self.device), samples, d.target_layer_ids, self.max_new_tokens
            )
        else:
            ids, feats, first, ends = capture(
                self.target,
                self.builder.on(self.device),
                [s[-1] for s in samples],
                d.target_layer_ids,
                self.max_new_tokens,
            )
        return [
            make_blocks(ids[r], feats[r], first, ends[r], d.block_size, d.context_len)
            for r in range(len(samples))
        ]

    def on_train_end(self) -> None:
        if self.hidden_cache is not None:
            shard = self.hidden_cache.flush()
            log.info(
                "drafter: offline cache %s holds %d samples (new shard: %s)",
                self.hidden_cache.dir,
                len(self.hidden_cache),
                shard,
            )

    def loss(
        self, anchor: torch.Tensor, ctx: torch.Tensor, labels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lm = self.target.vlm
        hidden = self.drafter.hidden(lm.model.language_model.embed_tokens, anchor, ctx)
        return weighted_block_ce(hidden, lm.lm_head, labels, self.weights, self.cfg.loss_chunk)

    def training_step(self, samples: list[list[Window]], batch_idx: int) -> torch.Tensor:
        anchor, ctx, labels = self.blocks(samples)
        # samples: windows; tokens: the block positions trained
        self.step_counts = StepCounts(len(samples), int((labels != IGNORE).sum()))
        loss, acc = self.loss(anchor, ctx, labels)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(anchor))
        self.log("train/acc_pos1", acc[0], batch_size=len(anchor))
        return loss

    def validation_step(self, rollouts: list[list[Window]], batch_idx: int) -> None:
        builder = self.builder.on(self.device)
        self.val_stats += closed_loop(self.target, self.drafter, builder, rollouts, self.max_new_tokens)[0]

    def on_validation_epoch_end(self) -> None:
        if not self.val_stats:
            return
        s = summarize(self.val_stats, self.drafter.cfg.block_size)
        self.log("val/tau", s["tau"], prog_bar=True)
        self.log("val/tau_ceiling", s["tau_ceiling"])
        self.log("val/tau_ratio", s["tau_ratio"])
        self.val_stats = []

    def configure_optimizers(self):
        o = self.cfg.optimizer
        opt = torch.optim.AdamW(param_groups(self.drafter, o.lr, o.weight_decay))
        n = run_steps(self, self.total_steps)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, 0, n, o.warmup))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def save_histogram(summary: dict[str, Any], block: int, path: Path) -> Path:
    k = np.arange(block)
    fig, ax = subplots(1, 2, figsize=(10, 3.6))
    h, c = np.array(summary["accepted_histogram"]), np.array(summary["ceiling_histogram"])
    ax[0].bar(k - 0.2, h / max(1, h.sum()), 0.4, label=f"drafter (τ {summary['tau']:.2f})")
    ax[0].bar(k + 0.2, c / max(1, c.sum()), 0.4, label=f"perfect drafter (τ {summary['tau_ceiling']:.2f})")
    ax[0].set(xlabel="draft tokens accepted per round", ylabel="fraction of rounds", title=f"block {block}")
    ax[0].legend()
    ax[1].plot(range(1, block), summary["acceptance_by_position"], marker="o")
    ax[1].set(
        xlabel="block position k", ylabel="P(accepted)", ylim=(0, 1.02), title="per-position acceptance"
    )
    return save_figure(fig, path)


class _Rollouts(torch.utils.data.Dataset):
    def __init__(self, rollouts: list[list[Window]]):
        self.rollouts = rollouts

    def __len__(self) -> int:
        return len(self.rollouts)

    def __getitem__(self, i: int) -> list[Window]:
        return self.rollouts[i]


def run(cfg: DictConfig) -> dict[str, Any]:
    start(cfg)
    L.seed_everything(cfg.seed, workers=True)
    block = int(cfg.block)
    base_dir = resolve_base(cfg)
    # base and dataset are checked (and the data prepared) before any weight is read
    base = checked_base(cfg, base_dir)
    prepared_dir, prep = ensure_prepared(cfg, base.vla_config)
    fingerprint = base.fingerprint  # of the target loaded now, recorded in the export
    target, tokenizer = base.load(**base_options(cfg)), base.tokenizer()
    dcfg = section(cfg, "drafter", DrafterSection)
    eval_cfg = section(cfg, "eval", DrafterEvalSchema)
    drafter = _new_drafter(target, dcfg, block)
    builder = BatchBuilder(target, tokenizer)
    eval_context = eval_cfg.context or dcfg.context
    l_range = tuple(dcfg.rollout) if dcfg.context == "streaming" else (1, 1)
    dm = build_datamodule(cfg, prepared_dir, target.cfg, list, l_range=l_range)
    # held-out rollouts: the last window is drafted, after eval.rollout - 1 streamed ones if streaming
    steps = eval_cfg.rollout if eval_context == "streaming" else 1
    held_out_set = eval_set(cfg, target.cfg, dm)
    val = held_out_set.rollouts(eval_cfg.windows_per_clip, steps)[: eval_cfg.max_windows]
    val_loader = DataLoader(_Rollouts(val), batch_size=8, collate_fn=list)
    best = ModelCheckpoint(
        dirpath=Path(cfg.paths.output_dir) / "checkpoints",
        filename="best-tau",
        monitor="val/tau",
        mode="max",
        save_top_k=1,
        auto_insert_metric_name=False,
    )
    trainer = build_trainer(cfg, callbacks=[best])
    total = trainer.max_steps  # -1 for epoch-based runs: estimated once the trainer is attached
    module = DrafterModule(target, drafter, builder, dcfg, total, dcfg.decode.max_new_tokens, cfg.seed)
    module.frozen_from = fingerprint
    module.best_tau_checkpoint = best
    if dcfg.offline_cache:
        module.hidden_cache = _offline_cache(dcfg, base_dir, fingerprint, drafter, prep["fingerprint"])

    def held_out() -> dict[str, Any]:
        unwrap_fsdp(module, module.full_trained_state)  # the drafter whole again, for eval and export
        device = trainer.strategy.root_device  # Lightning's teardown has moved the module to the CPU
        pairs, t_plain, t_spec = _best_tau_closed_loop(module, val, eval_cfg.max_new_tokens, device)
        summary = summarize(pairs, block)
        summary.update(
            block=block,
            context=dcfg.context,
            eval_context=eval_context,
            eval_rollout=steps,
            clips=len({r[-1].clip_id for r in val}),
            decode_seconds_plain=t_plain,
            decode_seconds_speculative=t_spec,
            decode_speedup=t_plain / t_spec,
            paper_tau_block8=5.6,
            eval_set=held_out_set.info(),
        )
        return summary

    loaders = {"train_dataloaders": _train_loader(dm, trainer), "val_dataloaders": val_loader}
    return fit_evaluate_export(
        cfg,
        trainer,
        module,
        loaders,
        job="drafter",
        evaluate=held_out,
        report=report,
        write_model=lambda d: save_drafter(drafter, d),
        parent=base_dir,
        data_fingerprint=prep["fingerprint"],
        # in metadata.json, not config.json: DFlash's loaders read that one
        metadata={
            "block_size": block,
            "context_len": drafter.cfg.context_len,
            "base_fingerprint": fingerprint,
        },
        undefined_ok=("tau_se", "tau_ceiling_se"),  # standard errors over clips: NaN below 2 clips
    )


def _new_drafter(target: AlpamayoVLA, dcfg: DrafterSection, block: int) -> Drafter:
    """A fresh drafter for ``target`` under the ``drafter`` section's shape."""
    return Drafter(
        drafter_config_for(
            target.cfg,
            dcfg.mask_token,
            block_size=block,
            num_hidden_layers=dcfg.num_hidden_layers,
            context_len=dcfg.context_len,
            target_layer_ids=list(dcfg.target_layer_ids or []),
        )
    )


def _offline_cache(
    dcfg: DrafterSection, base_dir: Path, fingerprint: str, drafter: Drafter, data_fingerprint: str
) -> HiddenStateCache:
    """The captured hidden states of ``drafter.offline_cache``, keyed by everything that shapes them
    (the key's values plain, as the cache records them)."""
    cache = HiddenStateCache(
        dcfg.offline_cache,
        {
            "target": str(base_dir),
            "target_metadata": read_export_metadata(base_dir),
            "target_fingerprint": fingerprint,  # another base at the same path is another cache
            "taps": drafter.cfg.target_layer_ids,
            "context": dcfg.context,
            "decode": dataclasses.asdict(dcfg.decode),
            "block": drafter.cfg.block_size,
            "context_len": drafter.cfg.context_len,
            "data": data_fingerprint,
        },
    )
    log.info("drafter: offline cache %s (%d samples already captured)", cache.dir, len(cache))
    return cache


def _best_tau_closed_loop(
    module: DrafterModule, val: list[list[Window]], max_new_tokens: int, device: torch.device
) -> tuple[list, float, float]:
    """The best-τ checkpoint's drafter (the last one's without it) drafting ``val``'s last windows in
    closed loop on ``device``: ``closed_loop``'s (plain, speculative) pairs and its plain and
    speculative seconds."""
    chosen = module.best_tau()
    if chosen is not None:
        state = torch.load(chosen["path"], map_location="cpu", weights_only=True)["state_dict"]
        module.load_state_dict(state)
        log.info("drafter: best τ checkpoint %s (τ %.3f)", chosen["path"], chosen["score"])
    module.to(device)
    what = "drafter: closed-loop evaluation"
    target, drafter, builder = module.target, module.drafter, module.builder.on(device)
    return closed_loop(target, drafter, builder, val, max_new_tokens, what)


def _train_loader(dm: DrivingDataModule, trainer: L.Trainer) -> DataLoader:
    dm.trainer = trainer
    dm.setup()
    return dm.train_dataloader()


def report(s: dict[str, Any], out: Path) -> Logged:
    png = save_histogram(s, s["block"], out / "acceptance.png")
    scored = s.get("eval_set", {}).get("label", "held-out clips")
    windows = f"{s['windows']} windows of {s['clips']} clips, {scored} ({s['rounds']} rounds)"
    contexts = f"trained on {s['context']} contexts, scored on {s['eval_context']}"
    t = Table(f"drafter block {s['block']}: closed-loop on {windows}; {contexts}", ["metric", "value"])
    t.add_row("τ (accepted + 1 per verify)", pm(s["tau"], s["tau_se"]))
    t.add_row("τ ceiling (perfect drafter, same CoCs)", pm(s["tau_ceiling"], s["tau_ceiling_se"]))
    t.add_row("τ / ceiling", f"{s['tau_ratio']:.2f}")
    t.add_row("paper τ (block 8, Alpamayo 1.5)", "5.6")
    t.add_row("acceptance by position", " ".join(f"{a:.2f}" for a in s["acceptance_by_position"]))
    t.add_row("decode speed-up vs greedy (CPU ratio)", f"{s['decode_speedup']:.2f}x")
    t.add_row("windows whose speculative CoC equals plain greedy", f"{s['lossless_fraction']:.2f}")
    show(t)
    write_json(out / "drafter_eval.json", s)
    return Logged(tables={"drafter_eval": t}, images={"acceptance": png})
