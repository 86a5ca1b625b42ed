"""``describe``: a model preset's components and parameter counts, without allocating weights.

With ``job=streaming_ft`` or ``job=drafter`` it also prints that job's per-GPU memory estimate for a
recipe's batch and rollout (``model/memory.py``): by default the real-run recipe named after the
model (``experiment=<job>/<model_type>``, e.g. streaming_ft/alpamayo1_5), else ``recipe=<job>/<name>``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from ..choices import ESTIMATED_JOBS
from ..compose import compose_job
from ..model.config import VLAConfig
from ..model.memory import (
    DDP,
    FULL_SHARD,
    SHARD_GRAD_OP,
    SINGLE,
    STRATEGIES,
    Levers,
    MemoryEstimate,
    MemoryPlan,
    compared_levers,
    estimate_drafter,
    estimate_streaming_ft,
    max_batch_that_fits,
)
from ..model.vla import AlpamayoVLA
from ..paths import RECIPES_DIR
from ..report import Table, show, write_json
from ..schema import section, validate
from ..schema.sections import DrafterSection, StreamingFTSection
from .common import to_plain
from .logs import Logged, record

# Components in Alpamayo's checkpoint layout, most specific prefix first.
COMPONENTS: tuple[tuple[str, str], ...] = (
    ("vision tower", "vlm.model.visual."),
    ("text embeddings", "vlm.model.language_model.embed_tokens."),
    ("text layers + norm", "vlm.model.language_model."),
    ("lm_head", "vlm.lm_head."),
    ("action expert", "expert."),
    ("action_in_proj", "action_in_proj."),
    ("action_out_proj", "action_out_proj."),
)


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    counts = {name: 0 for name, _ in COMPONENTS}
    for pname, p in model.named_parameters():
        for name, prefix in COMPONENTS:
            if pname.startswith(prefix):
                counts[name] += p.numel()
                break
        else:
            raise KeyError(f"parameter {pname} belongs to no known component")
    counts["total"] = sum(counts.values())
    return counts


def compose_recipe(job: str, recipe: str | None, model_type: str) -> DictConfig:
    """The job's config under ``recipe`` (default ``<job>/<model_type>`` when that recipe exists)."""
    name = recipe or f"{job}/{model_type}"
    if not (RECIPES_DIR / "experiment" / f"{name}.yaml").is_file():
        if recipe:
            raise FileNotFoundError(f"recipe={recipe}: no recipes/experiment/{recipe}.yaml")
        name = None
    overrides = [f"hydra.searchpath=[file://{RECIPES_DIR}]"] + ([f"experiment={name}"] if name else [])
    return compose_job(job, overrides)


def configured_levers(rc: DictConfig, activation_checkpointing: bool) -> Levers:
    """The levers the recipe's own configuration runs: strategy and world size from ``trainer``
    (``devices`` x ``num_nodes``), precision as the job resolves it, and the job section's
    ``activation_checkpointing``."""
    from .training import resolve_precision

    tr = to_plain(rc.trainer)
    devices = tr.get("devices", 1)
    if isinstance(devices, (list, tuple)):
        n = len(devices)
    elif isinstance(devices, str) and devices.strip("-").isdigit():
        n = int(devices)
    elif isinstance(devices, int):
        n = devices
    else:
        raise ValueError(
            f"describe: trainer.devices={devices!r}; the estimate needs the number of GPUs per node: "
            "set trainer.devices=N"
        )
    if n < 1:
        raise ValueError(f"describe: trainer.devices={devices!r}; set trainer.devices=N (GPUs per node)")
    world = n * int(tr.get("num_nodes", 1))
    strategy = str(tr.get("strategy", "auto"))
    if strategy == "auto":
        strategy = SINGLE if world == 1 else DDP
    elif strategy.startswith("ddp"):
        strategy = DDP
    elif strategy not in STRATEGIES:
        raise ValueError(
            f"describe: trainer.strategy={strategy!r} is not a plan the estimate models; expected auto, ddp, "
            f"{SHARD_GRAD_OP} or {FULL_SHARD} (Lightning's plain 'fsdp' has no wrap policy for the trained "
            "layers: use trainer=fsdp)"
        )
    return Levers(strategy, world, activation_checkpointing, resolve_precision(tr))


def memory_estimate(
    model: AlpamayoVLA, vla_cfg: VLAConfig, job: str, recipe: str | None
) -> tuple[MemoryEstimate, MemoryPlan, dict]:
    """The job's per-GPU estimate at the recipe's batch for the compared plans, the plan of the
    recipe's own configuration, and the largest batch that fits each."""
    rc = compose_recipe(job, recipe, vla_cfg.model_type)
    vla_cfg = dataclasses.replace(vla_cfg, dtype=str(rc.model.get("dtype", vla_cfg.dtype)))
    batch = int(rc.data.batch_size)
    # the estimated job's own section: its rollout or block shape, decode and activation checkpointing
    own = section(rc, job, StreamingFTSection if job == "streaming_ft" else DrafterSection)
    mine = configured_levers(rc, own.activation_checkpointing)
    levers = [*compared_levers(mine.world if mine.world > 1 else 8, mine.precision), mine]
    if isinstance(own, StreamingFTSection):
        from .streaming_ft import TRAINED_PARTS

        def at(b: int) -> MemoryEstimate:
            return estimate_streaming_ft(
                model,
                vla_cfg,
                batch=b,
                rollout_max=own.rollout[1],
                coc_tokens=own.decode.max_new_tokens,
                trained=tuple(TRAINED_PARTS),
                levers=levers,
            )
    else:
        from ..model.drafter import Drafter, drafter_config_for

        with torch.device("meta"):
            drafter = Drafter(
                drafter_config_for(
                    vla_cfg,
                    own.mask_token,
                    block_size=int(rc.block),
                    num_hidden_layers=own.num_hidden_layers,
                    context_len=own.context_len,
                    target_layer_ids=list(own.target_layer_ids or []),
                )
            )

        def at(b: int) -> MemoryEstimate:
            return estimate_drafter(
                model,
                drafter,
                vla_cfg,
                batch=b,
                block=int(rc.block),
                coc_tokens=own.decode.max_new_tokens,
                streaming=own.context == "streaming",
                num_anchors=own.num_anchors,
                loss_chunk=own.loss_chunk,
                levers=levers,
            )

    est = at(batch)
    fits = [max_batch_that_fits(at, est.budget_gib, i) for i in range(len(est.plans))]
    configured = est.plans.pop()
    configured.name = f"as configured: {configured.name}"
    max_batch = {p.name: n for p, n in zip(est.plans, fits, strict=False)}
    return (
        est,
        configured,
        {
            "recipe": recipe or f"{job}/{vla_cfg.model_type}",
            "precision": mine.precision,
            "max_batch": max_batch,
            "configured_max_batch": fits[-1],
        },
    )


def print_estimate(est: MemoryEstimate, configured: MemoryPlan, info: dict) -> None:
    title = f"{est.job} per-GPU memory (GiB), batch {est.batch} per GPU, recipe {info['recipe']}"
    table = Table(title, ["component", *(p.name for p in est.plans)])
    for name in dict.fromkeys(k for p in est.plans for k in p.parts):
        table.add_row(name, *(f"{p.parts[name]:.1f}" if name in p.parts else "-" for p in est.plans))
    for phase in est.plans[0].phase_totals():
        table.add_row(f"in {phase}", *(f"{p.phase_totals()[phase]:.1f}" for p in est.plans))
    table.add_row("total (the largest phase)", *(f"{p.total:.1f}" for p in est.plans))
    table.add_row(
        f"fits {est.budget_gib:.1f} GiB (80 GB)?", *("yes" if est.fits(p) else "no" for p in est.plans)
    )
    table.add_row("largest batch that fits", *(str(info["max_batch"][p.name]) for p in est.plans))
    lv = configured.levers
    mine = Table(
        f"{est.job} {configured.name} ({lv.strategy}, {lv.world} GPUs, {lv.precision}), "
        f"batch {est.batch} per GPU",
        ["component", "GiB"],
    )
    for name, gib in configured.parts.items():
        mine.add_row(name, f"{gib:.1f}")
    for phase, gib in configured.phase_totals().items():
        mine.add_row(f"in {phase}", f"{gib:.1f}")
    mine.add_row(f"total (peak in {configured.peak_phase})", f"{configured.total:.1f}")
    mine.add_row(f"fits {est.budget_gib:.1f} GiB (80 GB)?", "yes" if est.fits(configured) else "no")
    mine.add_row("largest batch that fits", str(info["configured_max_batch"]))
    notes = [f"  {note}" for note in est.notes]
    show(
        table,
        mine,
        *notes,
        "  an estimate of the large tensors only; leave a few GB for the CUDA context and fragmentation",
        min_width=110,
    )


def plan_summary(est: MemoryEstimate, plan: MemoryPlan) -> dict[str, Any]:
    levers = dataclasses.asdict(plan.levers) if plan.levers else {}
    return {
        "plan": plan.name,
        "total_gib": plan.total,
        "fits": est.fits(plan),
        "peak_phase": plan.peak_phase,
        "levers": levers,
        "phases_gib": plan.phase_totals(),
        "parts": plan.parts,
    }


def run(cfg: DictConfig) -> dict[str, Any]:
    validate(cfg, "describe")  # its `job` names the job estimated
    result, table = _describe(cfg)
    record(cfg, result, Logged(tables={"parameters": table}))
    return result


def _describe(cfg: DictConfig) -> tuple[dict[str, Any], Table]:
    vla_cfg = VLAConfig(**OmegaConf.to_container(cfg.model, resolve=True))
    with torch.device(cfg.device):
        model = AlpamayoVLA(vla_cfg)
    counts = count_parameters(model)
    table = Table(f"{cfg.model.get('model_type')} ({cfg.device})", ["component", "parameters"])
    for name, n in counts.items():
        table.add_row(name, f"{n:,}")
    show(table)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "model_summary.json", counts)
    if cfg.job in ESTIMATED_JOBS:
        est, configured, info = memory_estimate(model, vla_cfg, cfg.job, cfg.get("recipe"))
        print_estimate(est, configured, info)
        summary = {
            "job": est.job,
            "batch": est.batch,
            "seq_len": est.seq_len,
            "budget_gib": est.budget_gib,
            **info,
            "as_configured": plan_summary(est, configured),
            "plans": {
                p.name: {"total_gib": p.total, "fits": est.fits(p), "peak_phase": p.peak_phase, **p.parts}
                for p in est.plans
            },
        }
        write_json(out / "memory_estimate.json", summary)
        return {**counts, "memory": summary}, table
    return counts, table  # job=describe (the schema allows it and the estimated jobs only)
