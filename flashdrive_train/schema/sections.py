"""Every config group's schema and each job's: types and constraints only (every field defaults to
``???``: the values live in ``conf/``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from omegaconf import MISSING

from ..choices import (
    DRAFTER_CONTEXTS,
    DRAFTER_MASK_TOKENS,
    ESTIMATED_JOBS,
    EVAL_DATA_SOURCES,
    PRECISIONS,
    QUANT_MODES,
    ROW_SWITCHES,
    TRAINER_KEYWORDS,
)
from ..data.evalset import eval_data_errors
from .checks import (
    Check,
    above,
    at_least,
    between,
    each,
    is_interpolation,
    is_number,
    one_of,
    ordered_pair,
    setting,
    target,
)

# ---------------------------------------------------------------------------------------------
# sections shared by several jobs


@dataclass
class PathsSchema:
    root_dir: str = setting()
    log_dir: str = setting()
    output_dir: str = setting()
    cache_dir: str = setting()


def _devices(v: Any) -> str | None:
    ok = (
        (isinstance(v, int) and not isinstance(v, bool) and v >= -1)
        or isinstance(v, str)
        or (isinstance(v, list) and all(isinstance(x, int) and x >= 0 for x in v))
    )
    return None if ok else "an int >= -1 (-1: all), a string ('auto', '0,1') or a list of GPU indices"


def _deterministic(v: Any) -> str | None:
    return None if v is None or isinstance(v, bool) or v == "warn" else "true, false, 'warn' or null"


# Types and ranges of the Trainer keywords worth refusing before any work (a bad value of another
# keyword, e.g. ``accelerator``, is refused by Lightning when the trainer is built)
_TRAINER_TYPED: dict[str, tuple[Any, Check | None]] = {
    "devices": (Any, _devices),
    "num_nodes": (int, at_least(1)),
    "precision": (int | str | None, one_of(*PRECISIONS, None)),
    "fast_dev_run": (int | bool, at_least(0)),
    "max_epochs": (int | None, at_least(-1)),
    "min_epochs": (int | None, at_least(0)),
    "max_steps": (int, at_least(-1)),
    "min_steps": (int | None, at_least(0)),
    "limit_train_batches": (int | float | None, at_least(0)),
    "limit_val_batches": (int | float | None, at_least(0)),
    "limit_test_batches": (int | float | None, at_least(0)),
    "limit_predict_batches": (int | float | None, at_least(0)),
    "overfit_batches": (int | float, at_least(0)),
    "val_check_interval": (Any, above(0)),  # steps (int), an epoch fraction, a time, or null
    "check_val_every_n_epoch": (int | None, at_least(1)),
    "num_sanity_val_steps": (int | None, at_least(-1)),
    "log_every_n_steps": (int | None, at_least(1)),
    "enable_checkpointing": (bool | None, None),
    "enable_progress_bar": (bool | None, None),
    "enable_model_summary": (bool | None, None),
    "accumulate_grad_batches": (int, at_least(1)),
    "gradient_clip_val": (int | float | None, at_least(0)),
    "gradient_clip_algorithm": (str | None, one_of("norm", "value", None)),
    "deterministic": (Any, _deterministic),
    "benchmark": (bool | None, None),
    "inference_mode": (bool, None),
    "use_distributed_sampler": (bool, None),
    "detect_anomaly": (bool, None),
    "barebones": (bool, None),
    "sync_batchnorm": (bool, None),
    "reload_dataloaders_every_n_epochs": (int, at_least(0)),
    "enable_autolog_hparams": (bool, None),
}


# ``lightning.Trainer``'s keyword arguments (``choices.TRAINER_KEYWORDS``: all but those
# ``jobs.training.build_trainer`` passes itself); closed, as Lightning refuses an unknown keyword anyway
def _trainer_field(keyword: str) -> tuple[str, Any, Any]:
    tp, check = _TRAINER_TYPED.get(keyword, (Any, None))
    return keyword, tp, setting(check)


TrainerSchema = dataclasses.make_dataclass(
    "TrainerSchema",
    [_trainer_field(k) for k in TRAINER_KEYWORDS],
    namespace={"__module__": __name__, "closed": True},
)


@dataclass
class DataSchema:
    """``conf/data/*.yaml``: the synthetic world's keys and PhysicalAI-AV's (each source uses its own)."""

    source: str = setting(one_of("synthetic", "physical_ai_av"))
    # synthetic
    num_clips: int = setting(at_least(1))
    seed: int = setting()
    world: dict[str, Any] = setting()  # typed by SyntheticWorldConfig (the second stage)
    # physical_ai_av
    root: str | None = setting()
    clip_ids: list[str] | None = setting()
    max_clips: int | None = setting(at_least(1))
    nav_table: str | None = setting()  # a navigation table (data/nav_table.py)
    # prepare
    prepared_dir: str | None = setting()
    prepared_root: str = setting()
    part_size: int = setting(at_least(1))
    prepare_workers: int = setting(at_least(0))
    strict: bool = setting()
    # training jobs
    batch_size: int = setting(at_least(1))
    num_workers: int = setting(at_least(0))
    # 0 would hold no clip out: every held-out metric would be a NaN
    val_fraction: float = setting(between(0, 1, lo_open=True, hi_open=True))
    per_clip_cap: int | None = setting(at_least(1))
    record_samples: str | None = setting()


@dataclass
class EvalDataSchema:
    """``conf/eval_data/*.yaml``: the clips held-out reports score. ``held_out`` sets only ``source``."""

    source: str = setting(one_of(*EVAL_DATA_SOURCES))
    # synthetic: a seed range of data's world, prepared like data
    num_clips: int = setting(at_least(1))
    seed: int = setting()
    world: dict[str, Any] = setting()  # ${data.world}: typed with data's
    prepared_dir: str | None = setting()
    prepared_root: str = setting()
    part_size: int = setting(at_least(1))
    prepare_workers: int = setting(at_least(0))
    strict: bool = setting()


def _eval_data_apart(v: Mapping[str, Any], prefix: str) -> list[str]:
    """``data.evalset.eval_data_errors``: a synthetic evaluation set of the synthetic world only,
    its seeds apart from the training clips'."""
    data, eval_data = v.get("data"), v.get("eval_data")
    if not isinstance(data, Mapping) or not isinstance(eval_data, Mapping):
        return []
    return eval_data_errors(data, eval_data)


@dataclass
class RatesSchema:
    """An optimizer's learning rate and weight decay."""

    lr: float = setting(above(0))
    weight_decay: float = setting(at_least(0))


@dataclass
class OptimizerSchema(RatesSchema):
    warmup: float = setting(at_least(0))  # steps, or a fraction of the run below 1


@dataclass
class JobSchema:
    """What every job's config has."""

    job: str = setting()
    paths: PathsSchema = field(default_factory=PathsSchema)
    model: dict[str, Any] = setting()  # typed by VLAConfig (the second stage)
    logger: dict[str, Any] | None = setting(entries=target)  # every job records into its loggers


@dataclass
class DataJobSchema(JobSchema):
    """A job that reads prepared data (every job but ``describe``)."""

    cross_checks: ClassVar = staticmethod(_eval_data_apart)

    seed: int = setting()
    data: DataSchema = field(default_factory=DataSchema)
    eval_data: EvalDataSchema = field(default_factory=EvalDataSchema)
    summary_metrics: list[str] = setting()
    optimized_metric: str | None = setting()
    required: dict[str, str] | None = setting()


@dataclass
class BaseJobSchema(DataJobSchema):
    """A job that starts from a base checkpoint (or the cached tiny one)."""

    base: str | None = setting()
    backbone: str | None = setting()
    base_sft_overrides: list[str] = setting()


def _checkpoint_keep(v: Mapping[str, Any], prefix: str) -> list[str]:
    """``callbacks.checkpoint.keep`` (``jobs.callbacks.PeriodicCheckpoint``): how many periodic
    checkpoints stay; the callbacks group is otherwise a free mapping of ``_target_`` nodes."""
    callbacks = v.get("callbacks")
    entry = callbacks.get("checkpoint") if isinstance(callbacks, Mapping) else None
    keep = entry.get("keep", 0) if isinstance(entry, Mapping) else 0
    ok = isinstance(keep, int) and not isinstance(keep, bool) and keep >= -1
    if ok or keep == MISSING or is_interpolation(keep):
        return []
    return [f"{prefix}callbacks.checkpoint.keep={keep!r}: expected an int >= -1 (-1: keep all)"]


@dataclass
class TrainingJobSchema(BaseJobSchema):
    cross_checks: ClassVar = staticmethod(
        lambda v, prefix: [*_eval_data_apart(v, prefix), *_checkpoint_keep(v, prefix)]
    )

    ckpt_path: str | None = setting()
    resume_allow_changes: list[str] = setting()  # jobs.rundir.RUN_KEYS a resume may change
    trainer: TrainerSchema = field(default_factory=TrainerSchema)
    callbacks: dict[str, Any] | None = setting(entries=target)


def _warmup_before_steps(v: Mapping[str, Any], prefix: str) -> list[str]:
    warmup, steps = v.get("warmup"), v.get("steps")
    if is_number(warmup) and is_number(steps) and warmup >= steps:
        return [f"{prefix}warmup={warmup}: expected < {prefix}steps={steps} (no window would be scored)"]
    return []


# ---------------------------------------------------------------------------------------------
# each job's own sections


@dataclass
class SftSection:
    stage1_fraction: float = setting(between(0, 1))
    future_tokens: bool = setting()
    future_loss_weight: float = setting(at_least(0))
    stage1: OptimizerSchema = field(default_factory=OptimizerSchema)
    stage2: OptimizerSchema = field(default_factory=OptimizerSchema)


@dataclass
class WindowEvalSchema:
    """Held-out windows scored in batches (sft, velocity: its Euler steps are ``velocity.num_steps``)."""

    max_windows_per_clip: int = setting(at_least(1))
    max_windows: int | None = setting(at_least(1))
    batch_size: int = setting(at_least(1))
    num_samples: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class SftExportSchema:
    hf_vlm: bool = setting()  # also write <export>/hf_vlm, a transformers Qwen3-VL folder


@dataclass
class SftEvalSchema(WindowEvalSchema):
    num_steps: int | None = setting(at_least(1))
    plot_windows: int = setting(at_least(0))


@dataclass
class SftSchema(TrainingJobSchema):
    sft: SftSection = field(default_factory=SftSection)
    export: SftExportSchema = field(default_factory=SftExportSchema)
    eval: SftEvalSchema = field(default_factory=SftEvalSchema)


@dataclass
class DecodeSchema:
    temperature: float = setting(at_least(0))
    top_p: float = setting(between(0, 1, lo_open=True))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class AdamWSchema(RatesSchema):
    """``streaming_ft.optimizer``: its warm-up is the section's own (``streaming_ft.warmup``)."""

    betas: list[float] = setting(each(between(0, 1, hi_open=True)))
    eps: float = setting(above(0))


@dataclass
class StreamingFTSection:
    rollout: list[int] = setting(ordered_pair(1))  # L per batch, drawn from [lo, hi]
    decode: DecodeSchema = field(default_factory=DecodeSchema)
    optimizer: AdamWSchema = field(default_factory=AdamWSchema)
    warmup: float = setting(at_least(0))
    activation_checkpointing: bool = setting()
    nav_drop: float = setting(between(0, 1))  # on a guidance-trained base: samples without navigation


@dataclass
class StreamingEvalSchema:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    every: int = setting(at_least(1))
    num_samples: int = setting(at_least(1))
    num_steps: int | None = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class StreamingFTSchema(TrainingJobSchema):
    streaming_ft: StreamingFTSection = field(default_factory=StreamingFTSection)
    eval: StreamingEvalSchema = field(default_factory=StreamingEvalSchema)


@dataclass
class DrafterDecodeSchema:
    max_new_tokens: int = setting(at_least(1))


@dataclass
class DrafterSection:
    num_hidden_layers: int = setting(at_least(1))
    context_len: int = setting(at_least(1))
    target_layer_ids: list[int] | None = setting(each(at_least(0)))
    mask_token: str = setting(one_of(*DRAFTER_MASK_TOKENS))
    gamma: float | None = setting(above(0))
    context: str = setting(one_of(*DRAFTER_CONTEXTS))
    rollout: list[int] = setting(ordered_pair(1))
    offline_cache: str | None = setting()
    num_anchors: int | None = setting(at_least(1))
    loss_chunk: int | None = setting(at_least(1))
    activation_checkpointing: bool = setting()
    decode: DrafterDecodeSchema = field(default_factory=DrafterDecodeSchema)
    optimizer: OptimizerSchema = field(default_factory=OptimizerSchema)


@dataclass
class DrafterEvalSchema:
    max_windows: int | None = setting(at_least(1))
    windows_per_clip: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))
    context: str | None = setting(one_of(*DRAFTER_CONTEXTS, None))
    rollout: int = setting(at_least(1))


@dataclass
class DrafterSchema(TrainingJobSchema):
    block: int = setting(at_least(2))  # the drafter's block size (the paper's: 8 and 16)
    drafter: DrafterSection = field(default_factory=DrafterSection)
    eval: DrafterEvalSchema = field(default_factory=DrafterEvalSchema)


def _some_rows(v: Any) -> str | None:
    return None if v else "at least one row of engine switches"


def _row(v: Any) -> str | None:
    v = v or {}
    bad = sorted(set(v) - set(ROW_SWITCHES))
    if bad:
        return f"switches among {', '.join(ROW_SWITCHES)} (not {', '.join(bad)})"
    if v.get("quant", "none") not in QUANT_MODES:
        return f"quant one of {', '.join(QUANT_MODES)} (not {v['quant']!r})"
    flags = [k for k, x in v.items() if k != "quant" and not isinstance(x, bool)]
    return f"true or false for {', '.join(flags)}" if flags else None


@dataclass
class AdaptiveSchema:
    num_steps: int = setting(at_least(2))
    reuse: list[int] = setting(each(at_least(1)))

    @staticmethod
    def cross_checks(v: Mapping[str, Any], prefix: str) -> list[str]:
        n, reuse = v.get("num_steps"), v.get("reuse")
        bad = [r for r in reuse or [] if is_number(n) and is_number(r) and r >= n]
        return [f"{prefix}reuse={reuse}: expected steps in 1..{prefix}num_steps-1 ({n - 1})"] if bad else []


@dataclass
class EngineSchema:
    num_steps: int | None = setting(at_least(1))
    adaptive: AdaptiveSchema = field(default_factory=AdaptiveSchema)
    compile_mode: str = setting()
    dtype: str = setting(one_of("auto", "float32", "bfloat16", "float16"))
    quant_group_size: int = setting(at_least(1))
    cache_bucket: int = setting(at_least(1))
    # a guidance row's blend weight (null: config.json's inference_guidance_weight) and the flow's
    # initial-noise scale; optional, so configs written before them still validate
    guidance_weight: float | None = field(default=None, metadata={"check": None, "entries": None})
    noise_temperature: float = field(default=1.0, metadata={"check": above(0), "entries": None})


@dataclass
class TableEvalSchema:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    warmup_clips: int = setting(at_least(0))
    num_samples: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class EvalSchema(BaseJobSchema):
    device: str = setting()
    streaming_ft: str | None = setting()  # here: export folders, not the jobs' sections
    drafter: str | None = setting()
    streaming_ft_overrides: list[str] = setting()
    drafter_overrides: list[str] = setting()
    engine: EngineSchema = field(default_factory=EngineSchema)
    eval: TableEvalSchema = field(default_factory=TableEvalSchema)
    rows: dict[str, dict[str, Any] | None] = setting(_some_rows, entries=_row)  # _row types them


@dataclass
class ClosedLoopSection:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    plot_episodes: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class ClosedLoopSchema(BaseJobSchema):
    device: str = setting()
    streaming_ft: str | None = setting()
    drafter: str | None = setting()
    streaming_ft_overrides: list[str] = setting()
    drafter_overrides: list[str] = setting()
    engine: EngineSchema = field(default_factory=EngineSchema)
    closed_loop: ClosedLoopSection = field(default_factory=ClosedLoopSection)
    sim: dict[str, Any] = setting()  # typed by sim.ClosedLoopConfig (checked by the job)
    rows: dict[str, dict[str, Any] | None] = setting(_some_rows, entries=_row)  # _row types them


@dataclass
class VelocitySection:
    num_steps: int = setting(at_least(2))
    tolerances: list[float] = setting(each(at_least(0)))
    paper_reuse: list[int] = setting(each(at_least(1)))


@dataclass
class VelocitySchema(BaseJobSchema):
    velocity: VelocitySection = field(default_factory=VelocitySection)
    eval: WindowEvalSchema = field(default_factory=WindowEvalSchema)


@dataclass
class PrepareSchema(DataJobSchema):
    pass


# describe's own job word and the jobs it estimates
DESCRIBED_JOBS = ("describe", *ESTIMATED_JOBS)


@dataclass
class DescribeSchema(JobSchema):
    job: str = setting(one_of(*DESCRIBED_JOBS))  # another job: its per-GPU memory is estimated too
    recipe: str | None = setting()
    device: str = setting()


@dataclass
class MergeSchema:
    """``merge`` reads no data and no preset: its model is the base's."""

    job: str = setting()
    paths: PathsSchema = field(default_factory=PathsSchema)
    logger: dict[str, Any] | None = setting(entries=target)
    base: str | None = setting()
    backbone: str | None = setting()
    streaming_ft: str | None = setting()
    hf_vlm: bool = setting()
    dtype: str = setting(one_of("bfloat16", "float32"))


SCHEMAS: dict[str, type] = {
    "prepare": PrepareSchema,
    "sft": SftSchema,
    "streaming_ft": StreamingFTSchema,
    "drafter": DrafterSchema,
    "eval": EvalSchema,
    "velocity": VelocitySchema,
    "closed_loop": ClosedLoopSchema,
    "describe": DescribeSchema,
    "merge": MergeSchema,
}
