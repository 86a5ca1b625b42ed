"""``describe``: a model preset's components and parameter counts, without allocating weights.

With ``job=streaming_ft`` or ``job=drafter`` it also prints that job's per-GPU memory estimate for a
recipe's batch and rollout (``model/memory.py``): by default the real-run recipe named after the
model (``experiment=<job>/<model_type>``, e.g. streaming_ft/alpamayo1_5), else ``recipe=<job>/<name>``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from ..choices import ESTIMATED_JOBS
from ..compose import compose_job
from ..model.config import VLAConfig
from ..model.memory import MemoryEstimate, estimate_drafter, estimate_streaming_ft, max_batch_that_fits
from ..model.vla import AlpamayoVLA
from ..paths import RECIPES_DIR
from ..report import Table, show, write_json
from ..schema import validate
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


def memory_estimate(
    model: AlpamayoVLA, vla_cfg: VLAConfig, job: str, recipe: str | None
) -> tuple[MemoryEstimate, dict]:
    """The job's per-GPU estimate at the recipe's batch, and the largest batch that fits each plan."""
    import dataclasses

    rc = compose_recipe(job, recipe, vla_cfg.model_type)
    vla_cfg = dataclasses.replace(vla_cfg, dtype=str(rc.model.get("dtype", vla_cfg.dtype)))
    batch = int(rc.data.batch_size)
    if job == "streaming_ft":
        from .streaming_ft import TRAINED_PARTS

        sf = rc.streaming_ft

        def at(b: int) -> MemoryEstimate:
            return estimate_streaming_ft(
                model,
                vla_cfg,
                batch=b,
                rollout_max=int(sf.rollout[1]),
                coc_tokens=int(sf.decode.max_new_tokens),
                trained=tuple(TRAINED_PARTS),
            )
    else:
        from ..model.drafter import Drafter, drafter_config_for

        dc = rc.drafter
        with torch.device("meta"):
            drafter = Drafter(
                drafter_config_for(
                    vla_cfg,
                    dc.mask_token,
                    block_size=int(rc.block),
                    num_hidden_layers=int(dc.num_hidden_layers),
                    context_len=int(dc.context_len),
                    target_layer_ids=list(dc.target_layer_ids or []),
                )
            )

        def at(b: int) -> MemoryEstimate:
            return estimate_drafter(
                model,
                drafter,
                vla_cfg,
                batch=b,
                block=int(rc.block),
                coc_tokens=int(dc.decode.max_new_tokens),
                streaming=dc.context == "streaming",
            )

    est = at(batch)
    fits = {p.name: max_batch_that_fits(at, est.budget_gib, i) for i, p in enumerate(est.plans)}
    return est, {
        "recipe": recipe or f"{job}/{vla_cfg.model_type}",
        "precision": str(rc.trainer.get("precision")),
        "max_batch": fits,
    }


def print_estimate(est: MemoryEstimate, info: dict) -> None:
    title = f"{est.job} per-GPU memory (GiB), batch {est.batch} per GPU, recipe {info['recipe']}"
    table = Table(title, ["component", *(p.name for p in est.plans)])
    for name in dict.fromkeys(k for p in est.plans for k in p.parts):
        table.add_row(name, *(f"{p.parts[name]:.1f}" if name in p.parts else "-" for p in est.plans))
    table.add_row("total", *(f"{p.total:.1f}" for p in est.plans))
    table.add_row(
        f"fits {est.budget_gib:.1f} GiB (80 GB)?", *("yes" if est.fits(p) else "no" for p in est.plans)
    )
    table.add_row("largest batch that fits", *(str(info["max_batch"][p.name]) for p in est.plans))
    notes = [f"  {note}" for note in est.notes]
    show(
        table,
        *notes,
        "  an estimate of the large tensors only; leave a few GB for the CUDA context and fragmentation",
    )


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
        est, info = memory_estimate(model, vla_cfg, cfg.job, cfg.get("recipe"))
        print_estimate(est, info)
        summary = {
            "job": est.job,
            "batch": est.batch,
            "seq_len": est.seq_len,
            **info,
            "plans": {p.name: {"total_gib": p.total, "fits": est.fits(p), **p.parts} for p in est.plans},
        }
        write_json(out / "memory_estimate.json", summary)
        return {**counts, "memory": summary}, table
    elif cfg.job != "describe":
        raise ValueError(f"describe: job={cfg.job!r}; a memory estimate exists for {list(ESTIMATED_JOBS)}")
    return counts, table
